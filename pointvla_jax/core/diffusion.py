"""Noise schedules, samplers and the diffusion loss, as pure jit-able functions.

`DDIMScheduler` and `DDPMScheduler` reproduce the arithmetic of diffusers'
schedulers of the same names (float32 tables, "leading" timestep spacing, the
same order of operations), so a DexVLA policy head samples the same chunks here
as in PyTorch. They are frozen dataclasses of numpy constants: `step` and
`add_noise` take traced timesteps and can be called inside `jit`, `scan` and
`vmap`.

Shapes: `sample` / `model_output` are any (B, ...) array; `t` is a scalar or a
(B,) int32 array of timesteps in [0, num_train_timesteps).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

BetaSchedule = Literal["linear", "scaled_linear", "squaredcos_cap_v2"]
PredictionType = Literal["epsilon", "sample", "v_prediction"]


def make_betas(num_train_timesteps: int, beta_schedule: BetaSchedule, beta_start: float = 1e-4,
               beta_end: float = 0.02) -> np.ndarray:
    """The (num_train_timesteps,) float32 betas of diffusers' named schedules.

    squaredcos_cap_v2 (DexVLA's) is bit-exact; the linear ones can differ from
    torch.linspace's float32 arithmetic in the last bit.
    """
    if beta_schedule == "linear":
        return np.linspace(beta_start, beta_end, num_train_timesteps, dtype=np.float32)
    if beta_schedule == "scaled_linear":
        return (np.linspace(beta_start**0.5, beta_end**0.5, num_train_timesteps, dtype=np.float32) ** 2)
    if beta_schedule == "squaredcos_cap_v2":
        # The cosine schedule of Nichol & Dhariwal, computed in float64 and
        # stored in float32 as diffusers' betas_for_alpha_bar does.
        def alpha_bar(step: float) -> float:
            return math.cos((step + 0.008) / 1.008 * math.pi / 2) ** 2

        betas = [
            min(1 - alpha_bar((i + 1) / num_train_timesteps) / alpha_bar(i / num_train_timesteps), 0.999)
            for i in range(num_train_timesteps)
        ]
        return np.asarray(betas, dtype=np.float32)
    raise ValueError(f"unknown beta_schedule {beta_schedule!r}; expected linear, scaled_linear or squaredcos_cap_v2")


def _leading_timesteps(num_train_timesteps: int, num_inference_steps: int, steps_offset: int) -> np.ndarray:
    if not 0 < num_inference_steps <= num_train_timesteps:
        raise ValueError(
            f"num_inference_steps={num_inference_steps} must be in [1, num_train_timesteps={num_train_timesteps}]")
    step_ratio = num_train_timesteps // num_inference_steps
    timesteps = (np.arange(num_inference_steps) * step_ratio).round()[::-1].astype(np.int64) + steps_offset
    return timesteps.astype(np.int32)


@dataclasses.dataclass(frozen=True)
class _Schedule:
    num_train_timesteps: int = 1000
    beta_start: float = 1e-4
    beta_end: float = 0.02
    beta_schedule: BetaSchedule = "linear"
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    prediction_type: PredictionType = "epsilon"
    steps_offset: int = 0
    # Used by `step` to find the previous timestep, as diffusers' set_timesteps does.
    num_inference_steps: int = 10

    def __post_init__(self):
        if self.prediction_type not in ("epsilon", "sample", "v_prediction"):
            raise ValueError(f"unknown prediction_type {self.prediction_type!r}")
        make_betas(1, self.beta_schedule)  # validates the name early

    @property
    def betas(self) -> np.ndarray:
        return make_betas(self.num_train_timesteps, self.beta_schedule, self.beta_start, self.beta_end)

    @property
    def alphas_cumprod(self) -> np.ndarray:
        """(num_train_timesteps,) float32: torch.cumprod on CPU accumulates in float64, so this does too."""
        alphas = np.float32(1.0) - self.betas
        return np.cumprod(alphas.astype(np.float64)).astype(np.float32)

    def timesteps(self, num_inference_steps: int | None = None) -> np.ndarray:
        """(num_inference_steps,) int32, the values of diffusers' `set_timesteps` ("leading" spacing)."""
        return _leading_timesteps(self.num_train_timesteps, num_inference_steps or self.num_inference_steps,
                                  self.steps_offset)

    def with_inference_steps(self, num_inference_steps: int):
        """A copy whose `step` walks a schedule of `num_inference_steps` steps."""
        _leading_timesteps(self.num_train_timesteps, num_inference_steps, self.steps_offset)
        return dataclasses.replace(self, num_inference_steps=num_inference_steps)

    def _prev_timestep(self, t: Int[Array, "*b"]) -> Int[Array, "*b"]:
        return t - self.num_train_timesteps // self.num_inference_steps

    def alpha_prod(self, t: Int[Array, "*b"]) -> Float[Array, "*b"]:
        """ᾱ_t, float32 of t's shape (1 for t < 0)."""
        return self._alpha_prod(t, final=1.0)

    def _alpha_prod(self, t: Int[Array, "*b"], final: float) -> Float[Array, "*b"]:
        table = jnp.asarray(self.alphas_cumprod)
        return jnp.where(t >= 0, table[jnp.clip(t, 0, self.num_train_timesteps - 1)], jnp.float32(final))

    def _predict_original(self, model_output, sample, alpha_prod_t):
        alpha_prod_t = _expand_like(alpha_prod_t, sample)
        beta_prod_t = 1 - alpha_prod_t
        if self.prediction_type == "epsilon":
            pred_original = (sample - beta_prod_t**0.5 * model_output) / alpha_prod_t**0.5
            pred_epsilon = model_output
        elif self.prediction_type == "sample":
            pred_original = model_output
            pred_epsilon = (sample - alpha_prod_t**0.5 * pred_original) / beta_prod_t**0.5
        else:
            pred_original = alpha_prod_t**0.5 * sample - beta_prod_t**0.5 * model_output
            pred_epsilon = alpha_prod_t**0.5 * model_output + beta_prod_t**0.5 * sample
        if self.clip_sample:
            pred_original = jnp.clip(pred_original, -self.clip_sample_range, self.clip_sample_range)
        return pred_original, pred_epsilon

    def add_noise(self, original: Float[Array, "B ..."], noise: Float[Array, "B ..."],
                  t: Int[Array, " B"]) -> Float[Array, "B ..."]:
        """Forward process q(x_t | x_0): sqrt(ᾱ_t)·x_0 + sqrt(1-ᾱ_t)·noise, as diffusers' add_noise."""
        alpha_prod = jnp.asarray(self.alphas_cumprod)[t]
        sqrt_alpha = _expand_like(alpha_prod**0.5, original)
        sqrt_one_minus = _expand_like((1 - alpha_prod) ** 0.5, original)
        return (sqrt_alpha * original + sqrt_one_minus * noise).astype(original.dtype)


def _expand_like(values: Array, like: Array) -> Array:
    """Broadcast a scalar or (B,) array against a (B, ...) array."""
    values = jnp.asarray(values, jnp.float32)
    return values.reshape(values.shape + (1,) * (like.ndim - values.ndim))


@dataclasses.dataclass(frozen=True)
class DDIMScheduler(_Schedule):
    """DDIM (Song et al.) with diffusers' semantics; DexVLA's head samples with it.

    DexVLA's settings: `DDIMScheduler(num_train_timesteps=100,
    beta_schedule="squaredcos_cap_v2", clip_sample=True, set_alpha_to_one=True,
    prediction_type="epsilon")` and 10 inference steps.
    """

    set_alpha_to_one: bool = True

    def step(self, model_output: Float[Array, "B ..."], t: Int[Array, "*b"], sample: Float[Array, "B ..."],
             eta: float = 0.0, noise: Float[Array, "B ..."] | None = None) -> Float[Array, "B ..."]:
        """x_{t-1} from x_t: diffusers' `DDIMScheduler.step(...).prev_sample`.

        With eta > 0 the step is stochastic and `noise` (a standard normal of
        sample's shape) must be given.
        """
        pred_original, pred_epsilon = self.estimates(model_output, t, sample)
        return self.step_from_estimates(pred_original, pred_epsilon, t, sample, eta, noise)

    def estimates(self, model_output: Float[Array, "B ..."], t: Int[Array, "*b"],
                  sample: Float[Array, "B ..."]) -> tuple[Float[Array, "B ..."], Float[Array, "B ..."]]:
        """(x̂_0, ε̂) that the network's output implies at x_t (x̂_0 clipped when `clip_sample`): the first
        half of `step`, which a guided sampler corrects before the second (`step_from_estimates`)."""
        return self._predict_original(model_output, sample, self.alpha_prod(t))

    def step_from_estimates(self, pred_original: Float[Array, "B ..."], pred_epsilon: Float[Array, "B ..."],
                            t: Int[Array, "*b"], sample: Float[Array, "B ..."], eta: float = 0.0,
                            noise: Float[Array, "B ..."] | None = None) -> Float[Array, "B ..."]:
        """x_{t-1} = √ᾱ_prev·x̂_0 + √(1-ᾱ_prev-σ²)·ε̂ (+ σ·noise): the second half of `step`."""
        alpha_prod_t = self._alpha_prod(t, final=1.0)
        prev_t = self._prev_timestep(t)
        final = 1.0 if self.set_alpha_to_one else float(self.alphas_cumprod[0])
        alpha_prod_prev = self._alpha_prod(prev_t, final=final)
        std_dev = 0.0
        if eta:
            if noise is None:
                raise ValueError("DDIMScheduler.step with eta > 0 needs `noise`")
            beta_t, beta_prev = 1 - alpha_prod_t, 1 - alpha_prod_prev
            variance = (beta_prev / beta_t) * (1 - alpha_prod_t / alpha_prod_prev)
            std_dev = _expand_like(eta * variance**0.5, sample)
        alpha_prod_prev = _expand_like(alpha_prod_prev, sample)
        direction = (1 - alpha_prod_prev - std_dev**2) ** 0.5 * pred_epsilon
        prev = alpha_prod_prev**0.5 * pred_original + direction
        if eta:
            prev = prev + std_dev * noise
        return prev.astype(sample.dtype)


@dataclasses.dataclass(frozen=True)
class DDPMScheduler(_Schedule):
    """DDPM (Ho et al.) ancestral sampling with diffusers' semantics ("fixed_small" variance)."""

    def step(self, model_output: Float[Array, "B ..."], t: Int[Array, "*b"], sample: Float[Array, "B ..."],
             noise: Float[Array, "B ..."] | None = None) -> Float[Array, "B ..."]:
        """x_{t-1} from x_t: diffusers' `DDPMScheduler.step(...).prev_sample`.

        `noise` is the standard normal added for t > 0 (required unless every t is 0).
        """
        alpha_prod_t = self._alpha_prod(t, final=1.0)
        prev_t = self._prev_timestep(t)
        alpha_prod_prev = self._alpha_prod(prev_t, final=1.0)
        current_alpha = alpha_prod_t / alpha_prod_prev
        current_beta = 1 - current_alpha
        pred_original, _ = self._predict_original(model_output, sample, alpha_prod_t)
        beta_prod_t, beta_prod_prev = 1 - alpha_prod_t, 1 - alpha_prod_prev
        original_coeff = _expand_like(alpha_prod_prev**0.5 * current_beta / beta_prod_t, sample)
        sample_coeff = _expand_like(current_alpha**0.5 * beta_prod_prev / beta_prod_t, sample)
        prev = original_coeff * pred_original + sample_coeff * sample
        variance = jnp.maximum(beta_prod_prev / beta_prod_t * current_beta, 1e-20)
        if noise is None:
            if not isinstance(t, jax.core.Tracer) and np.all(np.asarray(t) == 0):
                return prev.astype(sample.dtype)
            raise ValueError("DDPMScheduler.step needs `noise` for t > 0")
        std = _expand_like(jnp.where(t > 0, variance**0.5, 0.0), sample)
        return (prev + std * noise).astype(sample.dtype)


Scheduler = DDIMScheduler | DDPMScheduler


def dexvla_scheduler(prediction_type: PredictionType = "epsilon", num_train_timesteps: int = 100) -> DDIMScheduler:
    """The DDIM schedule DexVLA's ScaleDP head trains and samples with; its checkpoints predict "epsilon"
    (an expert trained here may predict the clean "sample" or "v_prediction" on the same schedule).
    `num_train_timesteps` is DexVLA's `ScaleDPPolicyConfig.num_train_timesteps` (100 by default; a converted
    checkpoint's value lives in `ScaleDPConfig.num_train_timesteps`)."""
    return DDIMScheduler(num_train_timesteps=num_train_timesteps, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                         set_alpha_to_one=True, steps_offset=0, prediction_type=prediction_type,
                         num_inference_steps=10)


def check_prediction_type(scheduler: Scheduler, expert_prediction_type: str) -> None:
    """Refuses a schedule that reads the network's output as something other than what the expert predicts
    (an ε-expert sampled as if it predicted the clean chunk gives a wrong chunk, silently)."""
    if scheduler.prediction_type != expert_prediction_type:
        raise ValueError(f"the scheduler's prediction_type {scheduler.prediction_type!r} differs from the expert's "
                         f"{expert_prediction_type!r} (ScaleDPConfig.prediction_type)")


def training_target(scheduler: Scheduler, original: Float[Array, "B ..."], noise: Float[Array, "B ..."],
                    t: Int[Array, " B"]) -> Float[Array, "B ..."]:
    """What the network learns to output for x_t = add_noise(original, noise, t), by the schedule's
    prediction_type: the noise (epsilon), the clean sample, or v = sqrt(ᾱ_t)·noise - sqrt(1-ᾱ_t)·original
    (diffusers' get_velocity)."""
    if scheduler.prediction_type == "epsilon":
        return noise
    if scheduler.prediction_type == "sample":
        return original
    alpha_prod = jnp.asarray(scheduler.alphas_cumprod)[t]
    return (_expand_like(alpha_prod**0.5, original) * noise
            - _expand_like((1 - alpha_prod) ** 0.5, original) * original).astype(original.dtype)


def scan_schedule(
    scheduler: Scheduler,
    step: Callable[[Float[Array, "B ..."], Int[Array, ""], Int[Array, ""], Float[Array, "B ..."] | None],
                   Float[Array, "B ..."]],
    initial_noise: Float[Array, "B ..."],
    rng: jax.Array | None = None,
    eta: float = 0.0,
) -> Float[Array, "B ..."]:
    """Runs `step(x, t, i, noise) -> x_prev` over the whole schedule in one `lax.scan` from `initial_noise`.

    t is the i-th timestep of the schedule; `noise` is the step's standard normal of x's shape where the
    sampler is stochastic (DDPM, or DDIM with eta > 0), drawn from `rng`, else None.
    """
    timesteps = jnp.asarray(scheduler.timesteps())
    stochastic = isinstance(scheduler, DDPMScheduler) or eta > 0
    if stochastic and rng is None:
        raise ValueError(f"{type(scheduler).__name__} sampling with eta={eta} needs an rng")
    step_keys = jax.random.split(rng, len(timesteps)) if stochastic else jnp.zeros((len(timesteps),))

    def body(x, inputs):
        index, t, key = inputs
        noise = jax.random.normal(key, x.shape, x.dtype) if stochastic else None
        return step(x, t, index, noise), None

    x, _ = jax.lax.scan(body, initial_noise, (jnp.arange(len(timesteps)), timesteps, step_keys))
    return x


def sample_loop(
    scheduler: Scheduler,
    denoise: Callable[[Float[Array, "B ..."], Int[Array, ""], Int[Array, ""]], Float[Array, "B ..."]],
    initial_noise: Float[Array, "B ..."],
    rng: jax.Array | None = None,
    eta: float = 0.0,
) -> Float[Array, "B ..."]:
    """Runs the reverse process from `initial_noise` through the whole schedule in one `lax.scan`.

    `denoise(x, t, i)` returns the model output for sample x at timestep t, the
    i-th of the schedule (so callers can index per-step constants precomputed
    outside the loop). `rng` feeds the per-step noise of DDPM or DDIM with eta > 0.
    """
    def step(x, t, index, noise):
        model_output = denoise(x, t, index)
        if isinstance(scheduler, DDPMScheduler):
            return scheduler.step(model_output, t, x, noise=noise)
        if eta > 0:
            return scheduler.step(model_output, t, x, eta=eta, noise=noise)
        return scheduler.step(model_output, t, x)

    return scan_schedule(scheduler, step, initial_noise, rng, eta)


PREFIX_SCHEDULES = ("exp", "linear")


def prefix_weights(horizon: int, delay: Int[Array, ""], execute_horizon: Int[Array, ""],
                   schedule: str = "exp") -> Float[Array, " T"]:
    """Real-time chunking's (horizon,) float32 weights over a new chunk (Black et al. 2025, eq. 5).

    1 for the first `delay` actions (executed from the previous chunk before the new one arrives), a ramp
    down over the rest of the overlap, 0 for the last `execute_horizon` (nothing to agree with): wᵢ =
    clip((d−1−i)/(H−s−d+1) + 1, 0, 1), zeroed from i = H−s on; "exp" maps w to w·(eʷ−1)/(e−1). `delay`
    and `execute_horizon` may be traced int scalars: one compilation serves every delay.
    """
    if schedule not in PREFIX_SCHEDULES:
        raise ValueError(f"unknown prefix-weight schedule {schedule!r}; expected one of {PREFIX_SCHEDULES}")
    index = jnp.arange(horizon, dtype=jnp.float32)
    delay = jnp.asarray(delay, jnp.float32)
    end = horizon - jnp.asarray(execute_horizon, jnp.float32)  # the overlap's exclusive end
    weights = jnp.clip((delay - 1 - index) / jnp.maximum(end - delay + 1, 1.0) + 1, 0.0, 1.0)
    if schedule == "exp":
        # exactly 1 where w is (XLA may divide by multiplying with a rounded reciprocal)
        weights = jnp.where(weights >= 1, 1.0, weights * jnp.expm1(weights) / jnp.float32(math.e - 1))
    return jnp.where(index >= end, 0.0, weights).astype(jnp.float32)


def guidance_weight(alpha_prod: Float[Array, "*b"], max_guidance: Float[Array, ""]) -> Float[Array, "*b"]:
    """λ_t = min(β, 1/√(ᾱ_t(1−ᾱ_t))), float32: real-time chunking's weight min(β, ((1−τ)/τ)·(τ²+(1−τ)²)/(1−τ)²)
    at the flow time τ = √ᾱ/(√ᾱ+√(1−ᾱ)) of a variance-preserving step (`realtime_chunking_loop`)."""
    return jnp.minimum(jnp.asarray(max_guidance, jnp.float32), 1.0 / jnp.sqrt(alpha_prod * (1.0 - alpha_prod)))


def realtime_chunking_loop(
    scheduler: DDIMScheduler,
    denoise: Callable[[Float[Array, "B T A"], Int[Array, ""], Int[Array, ""]], Float[Array, "B T A"]],
    initial_noise: Float[Array, "B T A"],
    previous: Float[Array, "B T A"],
    weights: Float[Array, " T"] | Float[Array, "B T"],
    max_guidance: Float[Array, ""],
    rng: jax.Array | None = None,
    eta: float = 0.0,
) -> Float[Array, "B T A"]:
    """DDIM from `initial_noise` with real-time chunking's guidance toward `previous`, in one `lax.scan`.

    Deterministic DDIM is the Euler step of a flow in the coordinates A = x_t/(√ᾱ+√(1−ᾱ)) = τ·x̂₀ + (1−τ)·ε̂,
    τ = √ᾱ/(√ᾱ+√(1−ᾱ)), velocity x̂₀ − ε̂. So the paper's guidance carries over as it is: at every step the
    clean-chunk estimate x̂₀(x_t) and ε̂ of the network's output (`estimates`, unclipped), the correction
    g = (∂x̂₀/∂x_t)ᵀ [W ⊙ (previous − x̂₀)] from one `jax.vjp` through the network, the weight λ_t =
    `guidance_weight` (β clips it), and the velocity v + λ_t·g_A, g_A = (√ᾱ+√(1−ᾱ))·g. In DDIM's terms:
    x̂₀ ← x̂₀ + √(1−ᾱ)·λ_t·g (then clipped under `clip_sample`) and ε̂ ← ε̂ − √ᾱ·λ_t·g, which keep x_t =
    √ᾱ·x̂₀ + √(1−ᾱ)·ε̂, then DDIM's update from the guided pair. The gradient runs through the unclipped
    estimate (the clip would zero it wherever x̂₀ leaves the range). With all weights 0 the correction is
    skipped (a `lax.cond`) and the result equals `sample_loop`'s bit for bit.

    `previous` holds the previous chunk's not-yet-executed actions aligned to the new chunk's rows (rows
    where `weights` is 0 are ignored); `weights` (T,) or (B, T), e.g. `prefix_weights`; `max_guidance`
    β may be traced.
    """
    if not isinstance(scheduler, DDIMScheduler):
        raise ValueError("real-time chunking guides DDIM only (the expert's schedule); got "
                         f"{type(scheduler).__name__}")
    if previous.shape != initial_noise.shape:
        raise ValueError(f"previous actions {previous.shape} must have the chunk's shape {initial_noise.shape}")
    weights = jnp.asarray(weights, jnp.float32)
    weights = jnp.broadcast_to(weights, initial_noise.shape[:2])[..., None]
    unclipped = dataclasses.replace(scheduler, clip_sample=False)

    def guided(x, t, index, noise):
        def clean_estimate(sample):
            return unclipped.estimates(denoise(sample, t, index), t, sample)

        (original, epsilon), pullback = jax.vjp(clean_estimate, x)
        error = (previous - original) * weights
        (correction,) = pullback((error, jnp.zeros_like(epsilon)))
        alpha_prod = _expand_like(scheduler.alpha_prod(t), x)
        scale = guidance_weight(alpha_prod, max_guidance) * correction
        original = original + (1 - alpha_prod) ** 0.5 * scale
        epsilon = epsilon - alpha_prod**0.5 * scale
        if scheduler.clip_sample:
            original = jnp.clip(original, -scheduler.clip_sample_range, scheduler.clip_sample_range)
        return scheduler.step_from_estimates(original, epsilon, t, x, eta, noise)

    def plain(x, t, index, noise):
        return scheduler.step(denoise(x, t, index), t, x, eta, noise)

    # All weights 0 (d = 0 and s = H, or no previous chunk): today's step, with no backward pass. A branch
    # rather than a zero correction: the vjp's program fuses the forward differently, which moves the
    # result by an ulp; the branch keeps the plain sampler's bits.
    guide = jnp.any(weights > 0) & (jnp.asarray(max_guidance, jnp.float32) > 0)

    def step(x, t, index, noise):
        if noise is None:
            return jax.lax.cond(guide, lambda x_: guided(x_, t, index, None), lambda x_: plain(x_, t, index, None), x)
        return jax.lax.cond(guide, guided, plain, x, t, index, noise)


    return scan_schedule(scheduler, step, initial_noise, rng, eta)


def masked_epsilon_sse(pred: Float[Array, "B T A"], target: Float[Array, "B T A"],
                       is_pad: Bool[Array, "B T"]) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """(sum, count) float32 of DexVLA's loss: squared errors with padded chunk steps zeroed, and the number
    of elements B·T·A the mean divides by, padded ones included (DexVLA's denominator)."""
    if pred.shape != target.shape or is_pad.shape != pred.shape[:2]:
        raise ValueError(f"loss shapes disagree: pred {pred.shape}, target {target.shape}, is_pad {is_pad.shape}")
    squared = jnp.square(pred.astype(jnp.float32) - target.astype(jnp.float32))
    return jnp.sum(squared * (~is_pad)[..., None]), jnp.asarray(squared.size, jnp.float32)


def masked_epsilon_mse(pred: Float[Array, "B T A"], target: Float[Array, "B T A"],
                       is_pad: Bool[Array, "B T"]) -> Float[Array, ""]:
    """DexVLA's loss: the element-wise MSE with padded chunk steps zeroed, averaged over all elements.

    The mean runs over every element, padded ones included, exactly as
    `(mse * ~is_pad[..., None]).mean()` in DexVLA's ScaleDP.
    """
    total, count = masked_epsilon_sse(pred, target, is_pad)
    return total / count


def training_draws(row_keys: Array, horizon: int, action_dim: int,
                   num_train_timesteps: int) -> tuple[Float[Array, "B T A"], Int[Array, " B"]]:
    """DexVLA's training noise (B, T, A) f32 ~ N(0, 1) and timesteps (B,) int32 ~ U[0, num_train_timesteps).

    Row b draws from its own key `row_keys[b]` (B, 2) uint32 (or (B,) typed keys) alone, so a row's
    numbers do not depend on which device or micro-batch holds it.
    """
    def draw(key):
        noise_key, time_key = jax.random.split(key)
        return (jax.random.normal(noise_key, (horizon, action_dim), jnp.float32),
                jax.random.randint(time_key, (), 0, num_train_timesteps, jnp.int32))

    return jax.vmap(draw)(row_keys)

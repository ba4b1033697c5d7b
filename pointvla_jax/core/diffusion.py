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
        alpha_prod_t = self._alpha_prod(t, final=1.0)
        prev_t = self._prev_timestep(t)
        final = 1.0 if self.set_alpha_to_one else float(self.alphas_cumprod[0])
        alpha_prod_prev = self._alpha_prod(prev_t, final=final)
        pred_original, pred_epsilon = self._predict_original(model_output, sample, alpha_prod_t)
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
    timesteps = jnp.asarray(scheduler.timesteps())
    stochastic = isinstance(scheduler, DDPMScheduler) or eta > 0
    if stochastic and rng is None:
        raise ValueError(f"{type(scheduler).__name__} sampling with eta={eta} needs an rng")
    step_keys = jax.random.split(rng, len(timesteps)) if stochastic else jnp.zeros((len(timesteps),))

    def body(x, inputs):
        index, t, key = inputs
        model_output = denoise(x, t, index)
        if isinstance(scheduler, DDPMScheduler):
            x = scheduler.step(model_output, t, x, noise=jax.random.normal(key, x.shape, x.dtype))
        elif eta > 0:
            x = scheduler.step(model_output, t, x, eta=eta, noise=jax.random.normal(key, x.shape, x.dtype))
        else:
            x = scheduler.step(model_output, t, x)
        return x, None

    steps = (jnp.arange(len(timesteps)), timesteps, step_keys)
    x, _ = jax.lax.scan(body, initial_noise, steps)
    return x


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

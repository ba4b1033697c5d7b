"""The public import path of the noise schedules and samplers; they live in `pointvla_jax.core.diffusion`."""

from pointvla_jax.core.diffusion import (
    DDIMScheduler,
    DDPMScheduler,
    dexvla_scheduler,
    make_betas,
    masked_epsilon_mse,
    sample_loop,
    training_target,
)

__all__ = ["DDIMScheduler", "DDPMScheduler", "dexvla_scheduler", "make_betas", "masked_epsilon_mse", "sample_loop",
           "training_target"]

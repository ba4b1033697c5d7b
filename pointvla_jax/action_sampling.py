"""The README's public path of the chunk sampler; it lives in `pointvla_jax.models.sampling`."""

from pointvla_jax.models.sampling import SamplingParams, chunk_sampler, prepare_sampling_params, sample_action_chunk

__all__ = ["SamplingParams", "chunk_sampler", "prepare_sampling_params", "sample_action_chunk"]

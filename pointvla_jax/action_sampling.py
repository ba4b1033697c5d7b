"""The README's public path of the chunk sampler; it lives in `pointvla_jax.models.sampling`."""

from pointvla_jax.models.sampling import chunk_sampler, sample_action_chunk

__all__ = ["chunk_sampler", "sample_action_chunk"]

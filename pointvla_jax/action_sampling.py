"""The README's public path of the chunk sampler; it lives in `pointvla_jax.models.sampling`."""

from pointvla_jax.models.sampling import InferenceParams, chunk_sampler, prepare_inference_params, sample_action_chunk

__all__ = ["InferenceParams", "chunk_sampler", "prepare_inference_params", "sample_action_chunk"]

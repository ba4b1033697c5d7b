"""The public import path of the chunk sampler (docs/models.md); it lives in `pointvla_jax.models.sampling`."""

from pointvla_jax.models.sampling import (
    InferenceParams,
    RealtimeChunking,
    chunk_sampler,
    prepare_inference_params,
    realtime_chunk_sampler,
    sample_action_chunk,
)

__all__ = ["InferenceParams", "RealtimeChunking", "chunk_sampler", "prepare_inference_params",
           "realtime_chunk_sampler", "sample_action_chunk"]

"""The training loop's name for the batch layout, which lives with the policy (`pointvla_jax.policy.batches`)."""

from pointvla_jax.policy.batches import flatten_images, policy_batch

__all__ = ["flatten_images", "policy_batch"]

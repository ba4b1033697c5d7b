"""Point-cloud preprocessing as pure jnp functions: validation, workspace crop, fixed-count sampling.

A cloud is `points: (B, N, C)` float32 with C = 3 (xyz) or 6 (xyz + rgb) and a
validity mask `mask: (B, N)` bool; padding rows are kept in place and masked
so every shape stays static under `jit`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

VALID_POINT_DIMS = (3, 6)


def check_point_cloud(points, mask=None, *, point_dim: int | None = None, name: str = "points") -> None:
    """Raises a ValueError naming the problem if a (B, N, C) cloud is malformed.

    Shape checks always run; value checks (NaN/inf, empty clouds) run when the
    arrays are concrete, i.e. outside `jit` — call this at the boundary where
    data enters a compiled function.
    """
    shape = tuple(points.shape)
    if len(shape) != 3:
        raise ValueError(f"{name} must have shape (batch, num_points, {point_dim or '3|6'}), got {shape}")
    if shape[1] == 0:
        raise ValueError(f"{name} is an empty point cloud: shape {shape} has no points")
    expected = (point_dim,) if point_dim else VALID_POINT_DIMS
    if shape[2] not in expected:
        raise ValueError(f"{name} has {shape[2]} channels per point, expected {' or '.join(map(str, expected))}"
                         " (xyz or xyz+rgb)")
    if mask is not None and tuple(mask.shape) != shape[:2]:
        raise ValueError(f"{name} mask has shape {tuple(mask.shape)}, expected {shape[:2]}")
    if isinstance(points, jax.core.Tracer) or isinstance(mask, jax.core.Tracer):
        return
    values = np.asarray(points)
    valid = np.ones(shape[:2], bool) if mask is None else np.asarray(mask, bool)
    bad = ~np.isfinite(values).all(-1) & valid
    if bad.any():
        batch, index = np.argwhere(bad)[0]
        raise ValueError(f"{name} has {int(bad.sum())} non-finite (NaN/inf) valid points, "
                         f"first at batch {batch}, point {index}")
    empty = ~valid.any(-1)
    if mask is not None and empty.any():
        raise ValueError(f"{name} has no valid points for batch element(s) {np.flatnonzero(empty).tolist()}")


def crop_to_workspace(points: Float[Array, "B N C"], low: Float[Array, "3"], high: Float[Array, "3"],
                      mask: Bool[Array, "B N"] | None = None) -> Bool[Array, "B N"]:
    """The mask of points whose xyz lies inside the axis-aligned box [low, high] (and were valid)."""
    xyz = points[..., :3]
    inside = jnp.all((xyz >= jnp.asarray(low)) & (xyz <= jnp.asarray(high)), axis=-1)
    inside &= jnp.all(jnp.isfinite(points), axis=-1)
    return inside if mask is None else inside & mask


def _gather(points, mask, index):
    take = jax.vmap(lambda values, idx: values[idx])
    return take(points, index), take(mask, index)


def sample_uniform(rng: jax.Array, points: Float[Array, "B N C"], mask: Bool[Array, "B N"],
                   num_samples: int) -> tuple[Float[Array, "B M C"], Bool[Array, "B M"]]:
    """Draws `num_samples` valid points per cloud uniformly without replacement.

    Clouds with fewer valid points than `num_samples` keep all of them and pad
    with masked rows (the returned mask is False there).
    """
    batch, num_points = mask.shape
    # Valid points get a uniform key in [0, 1), invalid ones 2: the smallest
    # keys are a uniform subset of the valid points, padding comes last.
    keys = jax.random.uniform(rng, (batch, num_points))
    keys = jnp.where(mask, keys, 2.0)
    if num_samples > num_points:
        raise ValueError(f"cannot sample {num_samples} points from clouds of {num_points}")
    _, index = jax.lax.top_k(-keys, num_samples)
    return _gather(points, mask, index)


def sample_farthest(points: Float[Array, "B N C"], mask: Bool[Array, "B N"], num_samples: int,
                    start: Int[Array, " B"] | None = None) -> tuple[Float[Array, "B M C"], Bool[Array, "B M"]]:
    """Farthest-point sampling on xyz, `num_samples` iterations under one `fori_loop`.

    Starts at the first valid point (or `start`), then repeatedly takes the valid
    point farthest from those chosen. A cloud with fewer valid points than
    `num_samples` returns each valid point once, then masked padding.
    """
    batch, num_points = mask.shape
    if num_samples > num_points:
        raise ValueError(f"cannot sample {num_samples} points from clouds of {num_points}")
    xyz = points[..., :3].astype(jnp.float32)
    first = jnp.argmax(mask, axis=-1) if start is None else start
    dist = jnp.where(mask, jnp.inf, -1.0)
    chosen = jnp.zeros((batch, num_samples), jnp.int32)

    def body(i, state):
        chosen, dist, current = state
        chosen = chosen.at[:, i].set(current)
        here = jnp.take_along_axis(xyz, current[:, None, None], axis=1)
        dist = jnp.minimum(dist, jnp.sum(jnp.square(xyz - here), -1))
        dist = jnp.where(mask, dist, -1.0)
        return chosen, dist, jnp.argmax(dist, axis=-1).astype(jnp.int32)

    chosen, _, _ = jax.lax.fori_loop(0, num_samples, body, (chosen, dist, first.astype(jnp.int32)))
    sampled, sampled_mask = _gather(points, mask, chosen)
    # Past the valid count the loop revisits points: mask those repeats.
    count = jnp.sum(mask, axis=-1, keepdims=True)
    sampled_mask &= jnp.arange(num_samples)[None] < count
    return sampled, sampled_mask


def preprocess_point_cloud(rng: jax.Array, points: Float[Array, "B N C"], num_samples: int,
                           low: Float[Array, "3"], high: Float[Array, "3"], method: str = "uniform",
                           mask: Bool[Array, "B N"] | None = None
                           ) -> tuple[Float[Array, "B M C"], Bool[Array, "B M"]]:
    """Crop to the workspace box, then sample a fixed count ("uniform" or "farthest")."""
    check_point_cloud(points, mask)
    mask = crop_to_workspace(points, low, high, mask)
    if not isinstance(mask, jax.core.Tracer):
        empty = ~np.asarray(mask).any(-1)
        if empty.any():
            raise ValueError(f"no points inside the workspace box [{np.asarray(low)}, {np.asarray(high)}] "
                             f"for batch element(s) {np.flatnonzero(empty).tolist()}")
    points = jnp.where(mask[..., None], points, 0.0)
    if method == "uniform":
        return sample_uniform(rng, points, mask, num_samples)
    if method == "farthest":
        return sample_farthest(points, mask, num_samples)
    raise ValueError(f"unknown sampling method {method!r}; expected 'uniform' or 'farthest'")

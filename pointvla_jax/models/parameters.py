"""Parameter trees as data: their size, and the one rule that fits an expert's params to its config.

    n = parameter_count(params)                                   # every leaf, frozen or not
    expert_params = reconcile_injector(expert_config, expert_params, rng, source="DIR")

`reconcile_injector` is what converting a DexVLA checkpoint, starting training from a checkpoint,
loading a policy and dropping the point branch for the skip-block analysis all call: the point
injector is the only part of the expert a config can add or remove without retraining the rest.
"""

from __future__ import annotations

import jax
import numpy as np

from pointvla_jax.models.scaledp import ScaleDPConfig, init_injector

INJECTOR = "injector"


def parameter_count(params) -> int:
    """The number of scalars in a param tree (numpy or jax leaves)."""
    return sum(int(np.size(leaf)) for leaf in jax.tree_util.tree_leaves(params))


def _shapes(tree) -> dict:
    return {jax.tree_util.keystr(path): tuple(np.shape(leaf))
            for path, leaf in jax.tree_util.tree_leaves_with_path(tree)}


def reconcile_injector(expert: ScaleDPConfig, expert_params: dict, rng: jax.Array | int = 0, *,
                       source: str = "the params") -> dict:
    """`expert_params` made to fit `expert` (a new dict; the other subtrees are shared, not copied).

    * `expert.inject_blocks` empty: the injector (if any) is dropped — the vanilla 2D expert.
    * injecting, params without an injector: a fresh one from `rng` (an int is a seed), zero-initialised
      adapters, so the expert still computes what the 2D expert did.
    * injecting, params with an injector: kept, after checking that it was built for these blocks and
      sizes (otherwise a ValueError naming `source`, the differing entries and the fix).
    """
    params = dict(expert_params)
    if not expert.inject_blocks:
        params.pop(INJECTOR, None)
        return params
    if isinstance(rng, int):
        rng = jax.random.PRNGKey(rng)
    if INJECTOR not in params:
        params[INJECTOR] = jax.tree_util.tree_map(np.asarray, init_injector(expert, rng))
        return params
    want = _shapes(jax.eval_shape(lambda: init_injector(expert, jax.random.PRNGKey(0))))
    have = _shapes(params[INJECTOR])
    if want != have:
        differ = sorted(k for k in set(want) | set(have) if want.get(k) != have.get(k))
        raise ValueError(
            f"{source}: its point injector does not fit inject_blocks={expert.inject_blocks}, "
            f"point_dim={expert.point_dim} and the injector sizes of the config; differing entries "
            f"(config vs params): {[(k, want.get(k), have.get(k)) for k in differ[:6]]}. Use the inject_blocks "
            f"and point_dim it was trained with, or start from its 2D expert (drop the injector)")
    return params

"""Params laid out for inference on CPU: every 2-D `kernel` stored transposed, (out, in).

XLA:CPU's GEMM (its XNNPACK fusions in jaxlib 0.10.2) multiplies activations (M, in) by a kernel stored
(out, in) — PyTorch's `Linear` layout — about twice as fast as by Flax's (in, out) when M is small: the 50
rows of a batch-1 action chunk, the few hundred of a prompt (docs/benchmarks.md). Training and checkpoints
keep Flax's layout. At inference the model is applied to `flax_params(stored)`, whose `kernel.T` views XLA
folds into the matmuls: no transpose runs. A view must be taken where the kernel is used, inside a loop
body when the matmul is in one; taken once outside the loop, XLA would materialise it in Flax's layout.
"""

from __future__ import annotations

import dataclasses

import jax


@dataclasses.dataclass(frozen=True)
class InferenceParams:
    """A param tree with every 2-D `kernel` leaf stored transposed, (out, in); other leaves unchanged.

    Made once by `prepare_inference_params`; the samplers take it wherever they take a param tree.
    """

    transposed: dict


jax.tree_util.register_dataclass(InferenceParams, data_fields=["transposed"], meta_fields=[])


def _is_kernel(path, leaf) -> bool:
    return getattr(path[-1], "key", None) == "kernel" and leaf.ndim == 2


def _transpose_kernels(params: dict) -> dict:
    return jax.tree_util.tree_map_with_path(lambda path, leaf: leaf.T if _is_kernel(path, leaf) else leaf, params)


@jax.jit
def _transposed_copy(params: dict) -> InferenceParams:
    return InferenceParams(_transpose_kernels(params))


def prepare_inference_params(params: dict | InferenceParams) -> InferenceParams:
    """`params` in the inference layout: a transposed copy of each 2-D kernel (made once; memory for one
    more copy of the model's matrices while the original is kept)."""
    if isinstance(params, InferenceParams):
        return params
    return _transposed_copy(params)


def _is_stored(node) -> bool:
    return isinstance(node, InferenceParams)


def flax_params(params):
    """The Flax-layout tree to `apply`: every `InferenceParams` in `params` (the whole tree, or some of
    its subtrees) viewed back as (in, out) kernels; plain subtrees as they are. Call inside jit."""
    return jax.tree_util.tree_map(
        lambda node: _transpose_kernels(node.transposed) if _is_stored(node) else node, params, is_leaf=_is_stored)


def inference_layout_in_jit(params: dict | InferenceParams) -> InferenceParams:
    """Inside a compiled sampler: plain params transposed once per call (before its loop); the barrier keeps
    XLA from cancelling that transpose against the `flax_params` view, which would bring Flax's layout back."""
    if isinstance(params, InferenceParams):
        return params
    return InferenceParams(jax.lax.optimization_barrier(_transpose_kernels(params)))


__all__ = ["InferenceParams", "flax_params", "inference_layout_in_jit", "prepare_inference_params"]

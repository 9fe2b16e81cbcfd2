"""Repeated layers as one stacked module, run by ``jax.lax.scan``: trace and compile time stay flat in depth.

``stacked(make, count, rngs)`` builds ``count`` independently initialised copies of a layer with
``nnx.vmap`` (and ``nnx.split_rngs``), so every parameter gets a leading dimension named ``layers``
(the logical axis ``parallel.rules`` maps to no mesh axis). ``run_stack`` applies the layers in order:
with ``scan=True`` one ``lax.scan`` over the stacked parameters (the body is traced and compiled once,
whatever the depth); with ``scan=False`` a Python loop over the same parameters (one traced copy per
layer, the unrolled baseline that ``benchmarks/model_compile.py`` measures). The remat policy wraps
the per-layer body in both cases, so ``full``/``dots`` act on each layer as before.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from motionvla_jax.models.config_base import REMAT_POLICIES

LAYER_AXIS = "layers"


def stacked(make: Callable[[nnx.Rngs], nnx.Module], count: int, rngs: nnx.Rngs) -> nnx.Module:
    """``count`` copies of ``make(rngs)`` with fresh keys each, as one module of ``[count, ...]`` params."""
    if count < 1:
        raise ValueError(f"a layer stack needs at least one layer, got {count}")

    @nnx.split_rngs(splits=count)
    @nnx.vmap(in_axes=(0,), out_axes=0, transform_metadata={nnx.PARTITION_NAME: LAYER_AXIS})
    def build(layer_rngs: nnx.Rngs) -> nnx.Module:
        return make(layer_rngs)

    return build(rngs)


def stack_size(stack: nnx.Module) -> int:
    """Number of layers in a ``stacked`` module (the leading dimension of its parameters)."""
    return int(jax.tree.leaves(nnx.state(stack))[0].shape[0])


def _unstack(tree: Any, count: int) -> list[Any]:
    """Per-layer slices of every leaf; ``split`` transposes to a concatenate, so gradients stay one copy."""
    leaves, treedef = jax.tree.flatten(tree)
    parts = [[piece[0] for piece in jnp.split(leaf, count, axis=0)] for leaf in leaves]
    return [jax.tree.unflatten(treedef, [p[i] for p in parts]) for i in range(count)]


def run_stack(
    stack: nnx.Module,
    body: Callable[[nnx.Module, Any, Any], tuple[Any, Any]],
    carry: Any,
    xs: Any = None,
    *,
    remat: str = "none",
    scan: bool = True,
) -> tuple[Any, Any]:
    """``carry, ys`` of ``body(layer_i, carry, xs[i]) -> (carry, y_i)`` for every layer in order.

    ``xs`` is a pytree whose leaves have the layers as leading dimension (or None); ``ys`` comes back stacked
    the same way (None when ``body`` returns None). Layers hold no mutable state, so nothing is written back.
    """
    graphdef, params = nnx.split(stack)
    count = stack_size(stack)

    def step(carry, inputs):
        layer_params, x_i = inputs
        return body(nnx.merge(graphdef, layer_params), carry, x_i)

    if remat != "none":
        # Inside a scan the body is not CSE'd across iterations anyway; the loop needs prevent_cse.
        step = jax.checkpoint(step, policy=REMAT_POLICIES[remat], prevent_cse=not scan)
    if scan:
        return jax.lax.scan(step, carry, (params, xs))
    xs_slices = [None] * count if xs is None else _unstack(xs, count)
    ys = []
    for layer_params, x_i in zip(_unstack(params, count), xs_slices, strict=True):
        carry, y = step(carry, (layer_params, x_i))
        ys.append(y)
    if all(y is None for y in ys):
        return carry, None
    return carry, jax.tree.map(lambda *leaves: jnp.stack(leaves), *ys)

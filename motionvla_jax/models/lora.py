"""LoRA adapters on the model's ``Linear`` layers, built on Flax NNX's own ``nnx.LoRA`` and ``nnx.LoRAParam``.

Why a separate module: the base model stays exactly the model that inference loads (no adapter code in its graph);
``attach`` adds an ``Adapter`` (an ``nnx.LoRA`` with the usual ``alpha / rank`` scale and input dropout) as the
``lora`` child of each chosen ``Linear``, whose call then adds ``lora(x)`` to its output (the layout of
``nnx.LoRALinear``: the base params keep their paths, the adapter's are ``...q_proj.lora.lora_a`` /
``lora_b``). The Qwen2 decoder layers are one stacked module run by ``lax.scan`` (``models.stack``), so an adapter of
a stacked ``Linear`` is stacked the same way (``stacked``: params ``[layers, in, rank]`` and ``[layers, rank, out]``
with the logical axes ``(layers, <kernel in axis>, lora_rank)`` and ``(layers, lora_rank, <kernel out axis>)``); the
scan slices them with the layer's other params. ``lora_b`` starts at zero, so an attached model computes exactly
what its base computes until the first update.

``merge_into`` folds ``kernel + scale * A @ B`` into the kernels and drops the adapters: the result has the base
model's structure, which is what a LoRA run stores for inference. Dropout keys are never stored: a train step
attaches one step's keys (``enable_dropout``) to the model it rebuilt, so evaluation and inference, which do not,
are deterministic.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from motionvla_jax.models.layers import Linear
from motionvla_jax.models.stack import stacked
from motionvla_jax.parallel.rules import variable_logical_axes

LLM_MODULES = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
PROJECTOR = "projector"  # fc1, fc2 and fc3 of the vision -> LLM projector
MODULES = LLM_MODULES + (PROJECTOR,)
RANK_AXIS = "lora_rank"  # logical axis of the adapter rank (replicated: parallel.rules.DEFAULT_RULES)


class LoraDropoutKey(nnx.Variable):
    """Raw key data of one train step's adapter dropout (set inside the step, never part of a saved state)."""


class Adapter(nnx.LoRA):
    """``scale * dropout(x) @ lora_a @ lora_b`` with ``scale = alpha / rank`` (``nnx.LoRA`` without a base module;
    the ``Linear`` it is attached to adds it to its own output)."""

    def __init__(self, in_features: int, rank: int, out_features: int, *, alpha: float, dropout: float,
                 axes: Sequence[str | None], dtype, param_dtype, rngs: nnx.Rngs):
        in_axis, out_axis = axes
        super().__init__(
            in_features, rank, out_features, dtype=dtype, param_dtype=param_dtype, rngs=rngs,
            a_metadata={"out_sharding": (in_axis, RANK_AXIS), "eager_sharding": False},
            b_metadata={"out_sharding": (RANK_AXIS, out_axis), "eager_sharding": False},
        )
        self.scale = float(alpha) / rank
        self.dropout_rate = float(dropout)
        self.dropout_key: LoraDropoutKey | None = nnx.data(None)

    def __call__(self, x: jax.Array) -> jax.Array:
        if self.dropout_rate > 0 and self.dropout_key is not None:
            keep = jax.random.bernoulli(jax.random.wrap_key_data(self.dropout_key[...]), 1.0 - self.dropout_rate,
                                        x.shape)
            x = jnp.where(keep, x / (1.0 - self.dropout_rate), 0).astype(x.dtype)
        out = super().__call__(x)
        return out * jnp.asarray(self.scale, out.dtype)

    def delta(self) -> jax.Array:
        """``scale * A @ B`` in float32, ``[..., in, out]`` (leading layer axis for a stacked adapter)."""
        a = self.lora_a[...].astype(jnp.float32)
        b = self.lora_b[...].astype(jnp.float32)
        return self.scale * jnp.einsum("...ir,...ro->...io", a, b)


def _targets(model: nnx.Module, modules: Sequence[str]) -> Iterator[tuple[tuple, Linear]]:
    """The ``Linear`` layers named by ``modules``: LLM projections by name, every projector layer for ``projector``."""
    llm = set(modules) & set(LLM_MODULES)
    for path, module in nnx.iter_modules(model):
        if not isinstance(module, Linear) or not path:
            continue
        name = str(path[-1])
        if (str(path[0]) == "llm" and name in llm) or (str(path[0]) == PROJECTOR and PROJECTOR in modules):
            yield path, module


def attach(model: nnx.Module, *, rank: int, alpha: float, dropout: float = 0.0,
           modules: Sequence[str] = LLM_MODULES, param_dtype=jnp.float32, rngs: nnx.Rngs) -> nnx.Module:
    """Adds an ``Adapter`` to every chosen ``Linear`` of ``model`` (in place; returns ``model``).

    A stacked ``Linear`` (kernel ``[layers, in, out]``) gets a stacked adapter with independent ``lora_a`` per layer.
    The adapter computes in the layer's compute dtype; its params are ``param_dtype`` (float32 over a bf16 base).
    """
    unknown = sorted(set(modules) - set(MODULES))
    if unknown:
        raise ValueError(f"LoRA modules {unknown} are not among {list(MODULES)}")
    found = 0
    for path, linear in list(_targets(model, modules)):
        kernel = linear.kernel
        axes = variable_logical_axes(kernel) or (None,) * kernel.ndim
        in_features, out_features = kernel.shape[-2:]

        def make(layer_rngs: nnx.Rngs, axes=axes[-2:], shape=(in_features, out_features)) -> Adapter:
            return Adapter(shape[0], rank, shape[1], alpha=alpha, dropout=dropout, axes=axes, dtype=linear.dtype,
                           param_dtype=param_dtype, rngs=layer_rngs)

        if kernel.ndim == 2:
            linear.lora = make(rngs)
        elif kernel.ndim == 3:
            linear.lora = stacked(make, kernel.shape[0], rngs)
        else:
            raise ValueError(f"LoRA on {'.'.join(map(str, path))}: kernel of shape {kernel.shape} is not [in, out] "
                             f"or [layers, in, out]")
        found += 1
    if not found:
        raise ValueError(f"LoRA modules {list(modules)} match no Linear layer of the model")
    return model


def adapters(model: nnx.Module) -> Iterator[tuple[tuple, Linear]]:
    """``(path, linear)`` of every ``Linear`` that carries an adapter, in a fixed order."""
    for path, module in nnx.iter_modules(model):
        if isinstance(module, Linear) and module.lora is not None:
            yield path, module


def is_adapter(path, value) -> bool:
    """nnx filter predicate: the adapter parameters (``nnx.LoRAParam``)."""
    return isinstance(value, nnx.LoRAParam)


def merge_into(model: nnx.Module) -> nnx.Module:
    """Folds every adapter into its kernel (``kernel + scale * A @ B``, summed in float32, stored in the kernel's
    dtype) and removes the adapters, in place: the model then has its base structure."""
    for _, linear in list(adapters(model)):
        kernel = linear.kernel[...]
        linear.kernel[...] = (kernel.astype(jnp.float32) + linear.lora.delta()).astype(kernel.dtype)
        linear.lora = None
    return model


def enable_dropout(model: nnx.Module, key: jax.Array) -> None:
    """Gives every adapter its own dropout key derived from ``key`` (one per layer for stacked adapters)."""
    for index, (_, linear) in enumerate(adapters(model)):
        adapter = linear.lora
        if adapter.dropout_rate <= 0:
            continue
        own = jax.random.fold_in(key, index)
        if adapter.lora_a.ndim == 3:
            own = jax.random.split(own, adapter.lora_a.shape[0])
        adapter.dropout_key = LoraDropoutKey(jax.random.key_data(own))

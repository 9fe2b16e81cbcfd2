"""Static-shape key/value cache for autoregressive decoding.

Slots are shared across the batch: step ``t`` of every row writes slot ``index + t``. Rows of different
prompt lengths stay aligned because padding slots are marked invalid in ``valid`` and never attended;
each row's RoPE positions come from its own count of valid tokens, not from the slot number.
Keys and values of all layers live in one ``[layers, B, S, kv_heads, head_dim]`` array each, the layout
the scanned decoder stack reads layer ``i`` from and writes the new slots of layer ``i`` into.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class KVCache:
    keys: jax.Array  # [layers, B, S, kv_heads, head_dim], RoPE already applied
    values: jax.Array  # [layers, B, S, kv_heads, head_dim]
    valid: jax.Array  # bool [B, S]: slot holds a real token
    index: jax.Array  # int32 []: next slot to write

    @classmethod
    def create(
        cls, *, layers: int, batch: int, size: int, kv_heads: int, head_dim: int, dtype: jnp.dtype = jnp.float32
    ) -> KVCache:
        if min(layers, batch, size, kv_heads, head_dim) <= 0:
            raise ValueError(
                f"KV cache sizes must be positive: layers={layers} batch={batch} size={size} "
                f"kv_heads={kv_heads} head_dim={head_dim}"
            )
        zeros = jnp.zeros((layers, batch, size, kv_heads, head_dim), dtype)
        return cls(
            keys=zeros,
            values=zeros,
            valid=jnp.zeros((batch, size), bool),
            index=jnp.zeros((), jnp.int32),
        )

    @property
    def size(self) -> int:
        return int(self.valid.shape[1])

    @property
    def layers(self) -> int:
        return int(self.keys.shape[0])

    @property
    def batch(self) -> int:
        return int(self.valid.shape[0])


def write(cache_array: jax.Array, new: jax.Array, start: jax.Array) -> jax.Array:
    """``cache_array[:, start:start+L] = new`` with a traced ``start``."""
    zero = jnp.zeros((), jnp.int32)
    return jax.lax.dynamic_update_slice(
        cache_array, new.astype(cache_array.dtype), (zero, start.astype(jnp.int32)) + (zero,) * (new.ndim - 2)
    )

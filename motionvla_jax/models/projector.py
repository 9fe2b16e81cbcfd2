"""Prismatic's fused-GELU MLP projector: fused vision features -> LLM embedding width.

``Linear(F -> 4F) -> GELU -> Linear(4F -> D) -> GELU -> Linear(D -> D)``, all with bias, exact GELU
(Prismatic ``FusedMLPProjector``, arch "no-align+fused-gelu-mlp"; HF names ``projector.fc1/2/3``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from motionvla_jax.models.layers import Linear, gelu_exact
from motionvla_jax.parallel.rules import constrain


class Projector(nnx.Module):
    def __init__(
        self,
        vision_dim: int,
        llm_dim: int,
        *,
        dtype: jnp.dtype = jnp.float32,
        param_dtype: jnp.dtype = jnp.float32,
        rngs: nnx.Rngs,
    ):
        if vision_dim <= 0 or llm_dim <= 0:
            raise ValueError(f"Projector dims must be positive, got vision_dim={vision_dim}, llm_dim={llm_dim}")
        hidden = 4 * vision_dim  # Prismatic's initial_projection_dim
        common = dict(use_bias=True, dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.fc1 = Linear(vision_dim, hidden, axes=("embed", "mlp"), **common)
        self.fc2 = Linear(hidden, llm_dim, axes=("mlp", "embed"), **common)
        self.fc3 = Linear(llm_dim, llm_dim, axes=("embed", None), **common)

    def __call__(self, features: jax.Array) -> jax.Array:
        """``[B, N, F]`` -> ``[B, N, D]``."""
        h = constrain(gelu_exact(self.fc1(features)), ("batch", "length", "mlp"))
        h = gelu_exact(self.fc2(h))
        return constrain(self.fc3(h), ("batch", "length", "embed"))

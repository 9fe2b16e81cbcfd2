"""Small NNX layers shared by every model; each parameter carries its logical axis names.

Names are stored as ``out_sharding`` metadata with eager sharding off: models build the same way with
or without a mesh, and ``parallel.rules`` turns the names into shardings when the caller asks.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
from flax import nnx

Initializer = Callable[..., jax.Array]

DEFAULT_KERNEL_INIT: Initializer = nnx.initializers.normal(stddev=0.02)
DEFAULT_EMBED_INIT: Initializer = nnx.initializers.normal(stddev=0.02)


def make_param(
    init: Initializer, key: jax.Array, shape: Sequence[int], dtype: jnp.dtype, axes: Sequence[str | None]
) -> nnx.Param:
    """A parameter of ``shape`` named by ``axes`` (one logical name, or None, per dimension)."""
    if len(axes) != len(shape):
        raise ValueError(f"parameter of shape {tuple(shape)} needs {len(shape)} logical axes, got {tuple(axes)}")
    return nnx.Param(init(key, tuple(shape), dtype), out_sharding=tuple(axes), eager_sharding=False)


@jax.custom_vjp
def _kernel_grad_as_plain_gemm(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """Zeros shaped like ``x @ kernel`` whose gradient with respect to ``kernel`` is ``x^T @ g``, computed as a
    plain row-major GEMM over a materialized ``x^T`` (see ``Linear``); its gradient with respect to ``x`` is zero."""
    return jnp.zeros((*x.shape[:-1], kernel.shape[-1]), x.dtype)


def _kernel_grad_fwd(x, kernel):
    return _kernel_grad_as_plain_gemm(x, kernel), (x, kernel)


def _kernel_grad_bwd(residuals, g):
    x, kernel = residuals
    # The barrier keeps XLA from folding the transpose back into the dot's dimension numbers: the dot is then
    # [in, tokens] @ [tokens, out], which the XLA CPU backend hands to YNNPACK instead of an Eigen dot over a
    # column-major operand (plus a transposed copy of g) -- see docs/models.md, "Speed".
    xt = jax.lax.optimization_barrier(x.reshape(-1, x.shape[-1]).T)
    grad = jnp.dot(xt, g.reshape(-1, g.shape[-1]), preferred_element_type=jnp.float32)
    return jnp.zeros_like(x), grad.astype(kernel.dtype)


_kernel_grad_as_plain_gemm.defvjp(_kernel_grad_fwd, _kernel_grad_bwd)


def linear_apply(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """``x @ kernel`` with the same value and gradients as ``jnp.dot``; on the XLA CPU backend the kernel gradient
    runs as a plain GEMM (measured 18% of the Qwen2 train step on CPU). Elsewhere (GPU/TPU, whose GEMMs take
    transposed operands natively) it is ``jnp.dot`` itself. The forward dot stays a ``dot_general``, so remat
    policies that save dots see it as before."""
    if jax.default_backend() != "cpu":
        return jnp.dot(x, kernel)
    return jnp.dot(x, jax.lax.stop_gradient(kernel)) + _kernel_grad_as_plain_gemm(x, kernel)


class Linear(nnx.Module):
    """``y = x @ kernel + bias`` with kernel ``[in, out]`` named ``axes``; computes in ``dtype``."""

    def __init__(
        self,
        in_features: int,
        out_features: int,
        *,
        axes: tuple[str | None, str | None],
        use_bias: bool = True,
        dtype: jnp.dtype = jnp.float32,
        param_dtype: jnp.dtype = jnp.float32,
        kernel_init: Initializer = DEFAULT_KERNEL_INIT,
        rngs: nnx.Rngs,
    ):
        self.in_features, self.out_features = in_features, out_features
        self.dtype = dtype
        self.kernel = make_param(kernel_init, rngs.params(), (in_features, out_features), param_dtype, axes)
        self.bias = (
            make_param(nnx.initializers.zeros, rngs.params(), (out_features,), param_dtype, (axes[1],))
            if use_bias
            else None
        )
        self.lora: nnx.Module | None = nnx.data(None)  # a LoRA adapter (models.lora.attach) adds lora(x) to y

    def __call__(self, x: jax.Array) -> jax.Array:
        x = x.astype(self.dtype)
        y = linear_apply(x, self.kernel[...].astype(self.dtype))
        if self.bias is not None:
            y = y + self.bias[...].astype(self.dtype)
        if self.lora is not None:
            y = y + self.lora(x).astype(self.dtype)
        return y


class _ScaledNorm(nnx.Module):
    """Shared parts of the norms: eps, compute dtype and a ``[dim]`` scale initialised to ones."""

    def __init__(
        self,
        dim: int,
        *,
        eps: float = 1e-6,
        axis_name: str | None = "norm",
        dtype: jnp.dtype = jnp.float32,
        param_dtype: jnp.dtype = jnp.float32,
        rngs: nnx.Rngs,
    ):
        if not eps > 0:
            raise ValueError(f"{type(self).__name__} eps must be positive, got {eps}")
        self.eps, self.dtype = eps, dtype
        self.scale = make_param(nnx.initializers.ones, rngs.params(), (dim,), param_dtype, (axis_name,))


class RMSNorm(_ScaledNorm):
    """Root-mean-square norm; statistics in float32, scale applied in ``dtype`` (as HF Qwen2 does)."""

    def __call__(self, x: jax.Array) -> jax.Array:
        x32 = x.astype(jnp.float32)
        normed = x32 * jax.lax.rsqrt(jnp.mean(jnp.square(x32), axis=-1, keepdims=True) + self.eps)
        return self.scale[...].astype(self.dtype) * normed.astype(self.dtype)


class LayerNorm(_ScaledNorm):
    """Mean/variance norm with scale and optional bias; statistics in float32."""

    def __init__(self, dim: int, *, use_bias: bool = True, **kwargs):
        super().__init__(dim, **kwargs)
        axis_name = kwargs.get("axis_name", "norm")
        param_dtype = kwargs.get("param_dtype", jnp.float32)
        self.bias = (
            make_param(nnx.initializers.zeros, kwargs["rngs"].params(), (dim,), param_dtype, (axis_name,))
            if use_bias
            else None
        )

    def __call__(self, x: jax.Array) -> jax.Array:
        x32 = x.astype(jnp.float32)
        mean = jnp.mean(x32, axis=-1, keepdims=True)
        var = jnp.mean(jnp.square(x32 - mean), axis=-1, keepdims=True)
        y = (x32 - mean) * jax.lax.rsqrt(var + self.eps) * self.scale[...].astype(jnp.float32)
        if self.bias is not None:
            y = y + self.bias[...].astype(jnp.float32)
        return y.astype(self.dtype)


class Embed(nnx.Module):
    """Token embedding table ``[num, dim]``; ``attend`` is the tied output projection."""

    def __init__(
        self,
        num_embeddings: int,
        dim: int,
        *,
        axes: tuple[str | None, str | None] = ("vocab", "embed"),
        dtype: jnp.dtype = jnp.float32,
        param_dtype: jnp.dtype = jnp.float32,
        embedding_init: Initializer = DEFAULT_EMBED_INIT,
        rngs: nnx.Rngs,
    ):
        self.num_embeddings, self.dim, self.dtype = num_embeddings, dim, dtype
        self.embedding = make_param(embedding_init, rngs.params(), (num_embeddings, dim), param_dtype, axes)

    def __call__(self, ids: jax.Array) -> jax.Array:
        return jnp.take(self.embedding[...], ids, axis=0).astype(self.dtype)

    def attend(self, x: jax.Array) -> jax.Array:
        """``x @ embedding.T`` accumulated and returned in float32."""
        return jnp.einsum(
            "...d,vd->...v", x.astype(self.dtype), self.embedding[...].astype(self.dtype),
            preferred_element_type=jnp.float32,
        )


def gelu_exact(x: jax.Array) -> jax.Array:
    """The erf GELU (PyTorch ``nn.GELU()`` / HF ``gelu``), not the tanh approximation."""
    return jax.nn.gelu(x, approximate=False)

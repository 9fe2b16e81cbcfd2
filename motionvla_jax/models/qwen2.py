"""Qwen2.5 decoder in Flax NNX: GQA with q/k/v bias, split-halves RoPE, RMSNorm, SwiGLU, tied embeddings.

The model takes embeddings, not ids, so a VLA can prefill image patches and text together; ``embed``
turns ids into embeddings. ``valid`` marks real positions (right padding is allowed); attention is
causal over slots and never looks at invalid keys. With a ``KVCache`` the call writes its keys/values
at the cache's next slots and attends to everything cached so far.

The decoder layers are one stacked module (``models.stack``): every layer parameter has a leading
``layers`` dimension and the stack runs as one ``lax.scan`` (``scan_layers=False`` unrolls the same
parameters in Python, the baseline of ``benchmarks/model_compile.py``). The cache holds ``[layers, ...]``
arrays to match.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
from flax import nnx

from motionvla_jax.models.config_base import PrecisionMixin, RematPolicy
from motionvla_jax.models.kv_cache import KVCache, write
from motionvla_jax.models.layers import Embed, Linear, RMSNorm
from motionvla_jax.models.stack import run_stack, stacked
from motionvla_jax.parallel.rules import constrain


@dataclasses.dataclass(frozen=True)
class QwenConfig(PrecisionMixin):
    PRESET_KIND: ClassVar[str] = "Qwen"

    hidden: int
    layers: int
    heads: int
    kv_heads: int
    head_dim: int
    mlp: int
    vocab: int = 151936
    rope_theta: float = 1e6
    eps: float = 1e-6
    tie_embeddings: bool = True
    dtype: str = "float32"  # compute dtype
    param_dtype: str = "float32"  # master weights
    remat: RematPolicy = "none"
    scan_layers: bool = True  # one lax.scan over the stacked layers; False: the same params, unrolled

    def __post_init__(self):
        for name in ("hidden", "layers", "heads", "kv_heads", "head_dim", "mlp", "vocab"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"QwenConfig.{name} must be a positive int, got {value!r}")
        if self.heads % self.kv_heads:
            raise ValueError(f"QwenConfig.heads={self.heads} must be a multiple of kv_heads={self.kv_heads} (GQA)")
        if self.head_dim % 2:
            raise ValueError(f"QwenConfig.head_dim={self.head_dim} must be even for RoPE")
        if not self.rope_theta > 0 or not self.eps > 0:
            raise ValueError(f"QwenConfig.rope_theta={self.rope_theta} and eps={self.eps} must be positive")
        self.check_precision()


# Published Qwen2.5 config.json values (all tie word embeddings, rope_theta 1e6, rms_norm_eps 1e-6).
QWEN_PRESETS: dict[str, QwenConfig] = {
    "tiny": QwenConfig(hidden=64, layers=2, heads=4, kv_heads=2, head_dim=16, mlp=128, vocab=512),
    "0.5b": QwenConfig(hidden=896, layers=24, heads=14, kv_heads=2, head_dim=64, mlp=4864),
    "1.5b": QwenConfig(hidden=1536, layers=28, heads=12, kv_heads=2, head_dim=128, mlp=8960),
    "3b": QwenConfig(hidden=2048, layers=36, heads=16, kv_heads=2, head_dim=128, mlp=11008),
}
QwenConfig._presets = QWEN_PRESETS


def rope_tables(positions: jax.Array, head_dim: int, theta: float) -> tuple[jax.Array, jax.Array]:
    """cos, sin ``[B, L, head_dim]`` in float32, frequencies repeated over the two halves (HF layout)."""
    inv_freq = 1.0 / (theta ** (jnp.arange(0, head_dim, 2, dtype=jnp.float32) / head_dim))
    angles = positions.astype(jnp.float32)[..., None] * inv_freq
    angles = jnp.concatenate([angles, angles], axis=-1)
    return jnp.cos(angles), jnp.sin(angles)


def apply_rope(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """Rotate ``x [B, L, H, D]`` by split halves: ``x*cos + rotate_half(x)*sin``, in float32."""
    x32 = x.astype(jnp.float32)
    half = x.shape[-1] // 2
    rotated = jnp.concatenate([-x32[..., half:], x32[..., :half]], axis=-1)
    return (x32 * cos[:, :, None, :] + rotated * sin[:, :, None, :]).astype(x.dtype)


def attention_mask(query_slots: jax.Array, key_valid: jax.Array) -> jax.Array:
    """bool ``[B, L, S]``: key slot ``s`` is visible from query slot ``q`` iff ``s <= q`` and it is valid."""
    key_slots = jnp.arange(key_valid.shape[1], dtype=jnp.int32)
    causal = key_slots[None, :] <= query_slots[:, None]
    return causal[None] & key_valid[:, None, :]


def grouped_attention(q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array) -> jax.Array:
    """Softmax attention with query heads grouped over shared KV heads; scores and softmax in float32.

    q ``[B, L, H, D]``, k/v ``[B, S, K, D]``, mask bool ``[B, L, S]`` -> ``[B, L, H, D]``.
    """
    b, length, heads, dim = q.shape
    kv_heads = k.shape[2]
    group = heads // kv_heads
    # Head-major layouts make both einsums plain batched matmuls over (batch, kv head), with each KV
    # head's query group folded into the row dimension: no GQA repeat and no transposes inside the dots.
    qh = q.reshape(b, length, kv_heads, group, dim).transpose(0, 2, 3, 1, 4)
    qh = qh.reshape(b, kv_heads, group * length, dim)
    kh, vh = k.transpose(0, 2, 1, 3), v.transpose(0, 2, 1, 3)
    scores = jnp.einsum("bkqd,bksd->bkqs", qh, kh, preferred_element_type=jnp.float32) * (dim**-0.5)
    scores = scores.reshape(b, kv_heads, group, length, -1)
    # Finite fill: a row with no visible key (an all-padding row) gets uniform weights, not NaN.
    scores = jnp.where(mask[:, None, None], scores, jnp.finfo(jnp.float32).min)
    probs = jax.nn.softmax(scores, axis=-1).astype(v.dtype).reshape(b, kv_heads, group * length, -1)
    out = jnp.einsum("bkqs,bksd->bkqd", probs, vh).reshape(b, kv_heads, group, length, dim)
    return out.transpose(0, 3, 1, 2, 4).reshape(b, length, heads, dim)


CAUSAL_BLOCK = 64  # query rows per block when a no-cache pass skips the keys after each block


def causal_attention(
    q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array, block: int = CAUSAL_BLOCK
) -> jax.Array:
    """``grouped_attention`` for a mask that is causal from slot 0, skipping the keys no query can see.

    Queries go in blocks of ``block`` rows; block ``i`` attends to keys ``[0, (i + 1) * block)`` only. Keys
    after that are masked for every row of the block, and a masked key's weight is exactly 0, so for every row
    with at least one visible key the result is the full computation's up to summation order, with about half
    of the score/softmax work for long inputs. (Rows that see no key at all, i.e. padding, differ; nothing
    reads them.)
    """
    length = q.shape[1]
    if length <= block:
        return grouped_attention(q, k, v, mask)
    outs = []
    for lo in range(0, length, block):
        hi = min(lo + block, length)
        outs.append(grouped_attention(q[:, lo:hi], k[:, :hi], v[:, :hi], mask[:, lo:hi, :hi]))
    return jnp.concatenate(outs, axis=1)


class Attention(nnx.Module):
    def __init__(self, cfg: QwenConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        common = dict(dtype=cfg.compute_dtype, param_dtype=cfg.weight_dtype, rngs=rngs)
        self.q_proj = Linear(cfg.hidden, cfg.heads * cfg.head_dim, axes=("embed", "heads"), use_bias=True, **common)
        self.k_proj = Linear(cfg.hidden, cfg.kv_heads * cfg.head_dim, axes=("embed", "kv_heads"), use_bias=True, **common)
        self.v_proj = Linear(cfg.hidden, cfg.kv_heads * cfg.head_dim, axes=("embed", "kv_heads"), use_bias=True, **common)
        self.o_proj = Linear(cfg.heads * cfg.head_dim, cfg.hidden, axes=("heads", "embed"), use_bias=False, **common)

    def __call__(self, x, cos, sin, mask, cached_kv, start):
        """``(output, (k, v))``: ``k``/``v`` are this call's new keys/values (RoPE applied), ``[B, L, K, Dh]``.

        ``cached_kv`` is this layer's ``(keys, values)`` cache ``[B, S, K, Dh]``; the new ones are attended at
        slots ``start...`` without being written back (the caller stores them)."""
        cfg = self.cfg
        b, length, _ = x.shape
        q = self.q_proj(x).reshape(b, length, cfg.heads, cfg.head_dim)
        k = self.k_proj(x).reshape(b, length, cfg.kv_heads, cfg.head_dim)
        v = self.v_proj(x).reshape(b, length, cfg.kv_heads, cfg.head_dim)
        q = constrain(apply_rope(q, cos, sin), ("batch", "length", "heads", "head_dim"))
        k = constrain(apply_rope(k, cos, sin), ("batch", "length", "kv_heads", "head_dim"))
        v = constrain(v, ("batch", "length", "kv_heads", "head_dim"))
        if cached_kv is None:  # slots start at 0 and the mask is causal: later keys can be skipped
            out = causal_attention(q, k, v, mask)
        else:
            out = grouped_attention(q, write(cached_kv[0], k, start), write(cached_kv[1], v, start), mask)
        out = out.reshape(b, length, cfg.heads * cfg.head_dim)
        return self.o_proj(out), (k, v)


class MLP(nnx.Module):
    """SwiGLU: ``down(silu(gate(x)) * up(x))``, no biases."""

    def __init__(self, cfg: QwenConfig, *, rngs: nnx.Rngs):
        common = dict(use_bias=False, dtype=cfg.compute_dtype, param_dtype=cfg.weight_dtype, rngs=rngs)
        self.gate_proj = Linear(cfg.hidden, cfg.mlp, axes=("embed", "mlp"), **common)
        self.up_proj = Linear(cfg.hidden, cfg.mlp, axes=("embed", "mlp"), **common)
        self.down_proj = Linear(cfg.mlp, cfg.hidden, axes=("mlp", "embed"), **common)

    def __call__(self, x):
        h = jax.nn.silu(self.gate_proj(x)) * self.up_proj(x)
        return self.down_proj(constrain(h, ("batch", "length", "mlp")))


class DecoderLayer(nnx.Module):
    def __init__(self, cfg: QwenConfig, *, rngs: nnx.Rngs):
        norm = dict(eps=cfg.eps, dtype=cfg.compute_dtype, param_dtype=cfg.weight_dtype, rngs=rngs)
        self.attn_norm = RMSNorm(cfg.hidden, **norm)
        self.attn = Attention(cfg, rngs=rngs)
        self.mlp_norm = RMSNorm(cfg.hidden, **norm)
        self.mlp = MLP(cfg, rngs=rngs)

    def __call__(self, x, cos, sin, mask, cached_kv, start):
        attn_out, kv = self.attn(self.attn_norm(x), cos, sin, mask, cached_kv, start)
        x = constrain(x + attn_out, ("batch", "length", "embed"))
        x = constrain(x + self.mlp(self.mlp_norm(x)), ("batch", "length", "embed"))
        return x, kv


class Qwen2(nnx.Module):
    """The decoder stack. ``__call__(embeds, positions, valid, cache=None) -> (hidden, cache)``."""

    def __init__(self, cfg: QwenConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.embed_tokens = Embed(
            cfg.vocab, cfg.hidden, axes=("vocab", "embed"), dtype=cfg.compute_dtype, param_dtype=cfg.weight_dtype,
            rngs=rngs,
        )
        self.layers = stacked(lambda r: DecoderLayer(cfg, rngs=r), cfg.layers, rngs)  # params [layers, ...]
        self.final_norm = RMSNorm(
            cfg.hidden, eps=cfg.eps, dtype=cfg.compute_dtype, param_dtype=cfg.weight_dtype, rngs=rngs
        )
        self.lm_head = (
            None
            if cfg.tie_embeddings
            else Linear(
                cfg.hidden, cfg.vocab, axes=("embed", "vocab"), use_bias=False, dtype=cfg.compute_dtype,
                param_dtype=cfg.weight_dtype, rngs=rngs,
            )
        )

    def embed(self, tokens: jax.Array) -> jax.Array:
        """int ids ``[B, L]`` -> embeddings ``[B, L, D]`` in the compute dtype."""
        return constrain(self.embed_tokens(tokens), ("batch", "length", "embed"))

    def init_cache(self, batch: int, size: int) -> KVCache:
        cfg = self.cfg
        return KVCache.create(
            layers=cfg.layers, batch=batch, size=size, kv_heads=cfg.kv_heads, head_dim=cfg.head_dim,
            dtype=cfg.compute_dtype,
        )

    def __call__(
        self, embeds: jax.Array, positions: jax.Array, valid: jax.Array, *, cache: KVCache | None = None
    ) -> tuple[jax.Array, KVCache | None]:
        cfg = self.cfg
        if embeds.ndim != 3 or embeds.shape[-1] != cfg.hidden:
            raise ValueError(f"Qwen2 embeds must be [B, L, {cfg.hidden}], got {embeds.shape}")
        if positions.shape != embeds.shape[:2] or valid.shape != embeds.shape[:2]:
            raise ValueError(
                f"Qwen2 positions {positions.shape} and valid {valid.shape} must both be {embeds.shape[:2]}"
            )
        length = embeds.shape[1]
        valid = valid.astype(bool)
        if cache is None:
            start = jnp.zeros((), jnp.int32)
            key_valid = valid
        else:
            if cache.layers != cfg.layers:
                raise ValueError(f"KV cache has {cache.layers} layers, the model {cfg.layers}")
            if cache.batch != embeds.shape[0]:
                raise ValueError(f"KV cache batch {cache.batch} differs from input batch {embeds.shape[0]}")
            if length > cache.size:
                raise ValueError(f"input of length {length} does not fit a KV cache of {cache.size} slots")
            start = cache.index
            key_valid = write(cache.valid, valid, start)
        mask = attention_mask(start + jnp.arange(length, dtype=jnp.int32), key_valid)
        cos, sin = rope_tables(positions, cfg.head_dim, cfg.rope_theta)
        x = constrain(embeds.astype(cfg.compute_dtype), ("batch", "length", "embed"))
        run = dict(remat=cfg.remat, scan=cfg.scan_layers)
        if cache is None:

            def body(layer, x, _):
                return layer(x, cos, sin, mask, None, start)[0], None

            x, _ = run_stack(self.layers, body, x, **run)
            return self.final_norm(x), None

        def cached_body(layer, carry, i):
            x, keys, values = carry
            layer_kv = (jax.lax.dynamic_index_in_dim(keys, i, keepdims=False),
                        jax.lax.dynamic_index_in_dim(values, i, keepdims=False))
            x, (k, v) = layer(x, cos, sin, mask, layer_kv, start)
            at = (i, jnp.zeros((), jnp.int32), start, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))
            keys = jax.lax.dynamic_update_slice(keys, k[None].astype(keys.dtype), at)
            values = jax.lax.dynamic_update_slice(values, v[None].astype(values.dtype), at)
            return (x, keys, values), None

        layer_index = jnp.arange(cfg.layers, dtype=jnp.int32)
        (x, keys, values), _ = run_stack(self.layers, cached_body, (x, cache.keys, cache.values), layer_index, **run)
        new_cache = KVCache(keys=keys, values=values, valid=key_valid, index=start + length)
        return self.final_norm(x), new_cache

    def logits(self, hidden: jax.Array) -> jax.Array:
        """float32 ``[B, L, vocab]`` through the tied embedding or the separate ``lm_head``."""
        if self.lm_head is None:
            out = self.embed_tokens.attend(hidden)
        else:
            out = jnp.einsum(
                "bld,dv->blv", hidden.astype(self.cfg.compute_dtype), self.lm_head.kernel[...].astype(self.cfg.compute_dtype),
                preferred_element_type=jnp.float32,
            )
        return constrain(out, ("batch", "length", "vocab"))


def positions_from_valid(valid: jax.Array) -> jax.Array:
    """RoPE positions for right-padded rows: the count of valid tokens before each slot (pads repeat)."""
    return jnp.maximum(jnp.cumsum(valid.astype(jnp.int32), axis=1) - 1, 0)


def count_params_exact(cfg: QwenConfig) -> int:
    """Number of parameters of ``Qwen2(cfg)``, from one abstract build (no memory allocated)."""
    abstract = nnx.eval_shape(lambda: Qwen2(cfg, rngs=nnx.Rngs(0)))
    leaves = jax.tree.leaves(nnx.state(abstract, nnx.Param))
    return int(sum(leaf.size for leaf in leaves))


def count_params(cfg: QwenConfig) -> int:
    """Number of parameters of ``Qwen2(cfg)``. The stacked layers are built once under ``nnx.vmap``, so the
    abstract build takes well under a second even for the 3B preset (it took ~16 s with one module per layer)."""
    return count_params_exact(cfg)

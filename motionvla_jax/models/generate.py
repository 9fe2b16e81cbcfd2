"""Autoregressive generation for ``Qwen2``: one jitted prefill + KV-cache decode loop, static shapes.

The prompt is given as embeddings (a VLA prefills image patches and text) with a ``valid`` mask, so
right-padded prompts of different lengths share a batch. Each row continues from its own last valid
token; its new tokens take RoPE positions ``length, length + 1, ...``. Decoding is greedy at
temperature 0, otherwise categorical sampling; an optional allowed-token mask (per step or shared)
constrains the choice, e.g. to the 256 action ids.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from motionvla_jax.models.qwen2 import Qwen2, positions_from_valid


class GenerateInputError(ValueError):
    """Generation arguments with inconsistent shapes or values."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class GenerateOutput:
    tokens: jax.Array  # int32 [B, N]; after eos, rows repeat eos
    num_tokens: jax.Array  # int32 [B]: tokens up to and including the first eos (N when none)
    logits: jax.Array | None  # float32 [B, N, V] of each step, before masking, when asked for


def _choose(logits: jax.Array, allowed: jax.Array | None, key: jax.Array, temperature: jax.Array, greedy: bool):
    if allowed is not None:
        logits = jnp.where(allowed[None, :], logits, -jnp.inf)
    if greedy:
        return jnp.argmax(logits, axis=-1).astype(jnp.int32)
    return jax.random.categorical(key, logits / temperature, axis=-1).astype(jnp.int32)


@functools.partial(
    jax.jit, static_argnames=("graphdef", "max_new_tokens", "cache_size", "greedy", "eos_id", "return_logits")
)
def _generate(
    graphdef, state, embeds, valid, key, temperature, allowed, *, max_new_tokens, cache_size, greedy, eos_id,
    return_logits,
):
    model: Qwen2 = nnx.merge(graphdef, state)
    batch = embeds.shape[0]
    lengths = jnp.sum(valid, axis=1).astype(jnp.int32)
    hidden, cache = model(embeds, positions_from_valid(valid), valid, cache=model.init_cache(batch, cache_size))
    last = hidden[jnp.arange(batch), jnp.maximum(lengths - 1, 0)]
    first_logits = model.logits(last[:, None])[:, 0]
    keys = jax.random.split(key, max_new_tokens)
    step_allowed = (lambda t: None) if allowed is None else (lambda t: allowed[t])

    first = _choose(first_logits, step_allowed(0), keys[0], temperature, greedy)
    done = jnp.zeros((batch,), bool) if eos_id is None else first == eos_id

    def step(carry, t):
        cache, prev, done = carry
        ones = jnp.ones((batch, 1), bool)
        hidden, cache = model(model.embed(prev[:, None]), (lengths + t - 1)[:, None], ones, cache=cache)
        logits = model.logits(hidden)[:, 0]
        token = _choose(logits, step_allowed(t), keys[t], temperature, greedy)
        if eos_id is not None:
            token = jnp.where(done, eos_id, token)
            done = done | (token == eos_id)
        return (cache, token, done), (token, logits if return_logits else None)

    _, (rest, rest_logits) = jax.lax.scan(step, (cache, first, done), jnp.arange(1, max_new_tokens))
    tokens = jnp.concatenate([first[:, None], rest.T], axis=1)
    if eos_id is None:
        num_tokens = jnp.full((batch,), max_new_tokens, jnp.int32)
    else:
        hit = tokens == eos_id
        num_tokens = jnp.where(hit.any(axis=1), jnp.argmax(hit, axis=1) + 1, max_new_tokens).astype(jnp.int32)
    logits = None
    if return_logits:
        logits = jnp.concatenate([first_logits[:, None], jnp.swapaxes(rest_logits, 0, 1)], axis=1)
    return GenerateOutput(tokens=tokens, num_tokens=num_tokens, logits=logits)


def generate(
    model: Qwen2,
    embeds: jax.Array,
    valid: jax.Array,
    *,
    max_new_tokens: int,
    temperature: float = 0.0,
    key: jax.Array | None = None,
    allowed: jax.Array | np.ndarray | None = None,
    eos_id: int | None = None,
    cache_size: int | None = None,
    return_logits: bool = False,
) -> GenerateOutput:
    """Continue each prompt row by ``max_new_tokens`` tokens.

    ``embeds`` float ``[B, L, D]`` and ``valid`` bool ``[B, L]`` (right padding); ``allowed`` bool ``[V]``
    or ``[max_new_tokens, V]``; ``key`` is required when ``temperature > 0``; ``cache_size`` defaults to
    ``L + max_new_tokens``.
    """
    vocab = model.cfg.vocab
    if max_new_tokens < 1:
        raise GenerateInputError(f"max_new_tokens must be >= 1, got {max_new_tokens}")
    if embeds.ndim != 3 or valid.shape != embeds.shape[:2]:
        raise GenerateInputError(f"embeds {embeds.shape} must be [B, L, D] and valid {valid.shape} [B, L]")
    if not isinstance(valid, jax.core.Tracer):
        # The last prompt slot of a row is read at sum(valid) - 1: valid must be a non-empty prefix of every row.
        rows = np.asarray(valid, bool)
        prefix = np.arange(rows.shape[1])[None, :] < rows.sum(axis=1, keepdims=True)
        bad = np.flatnonzero(~rows[:, 0] | np.any(rows != prefix, axis=1))
        if bad.size:
            raise GenerateInputError(f"valid row {int(bad[0])} is not right-padded with at least one valid slot "
                                     f"(got {rows[int(bad[0])].astype(int).tolist()})")
    if temperature < 0:
        raise GenerateInputError(f"temperature must be >= 0, got {temperature}")
    greedy = temperature == 0.0
    if not greedy and key is None:
        raise GenerateInputError("sampling with temperature > 0 needs a PRNG key")
    needed = embeds.shape[1] + max_new_tokens - 1
    cache_size = needed if cache_size is None else int(cache_size)
    if cache_size < needed:
        raise GenerateInputError(f"cache_size {cache_size} < prompt {embeds.shape[1]} + {max_new_tokens - 1} steps")
    if allowed is not None:
        allowed = jnp.asarray(allowed, bool)
        if allowed.ndim == 1:
            allowed = jnp.broadcast_to(allowed, (max_new_tokens, allowed.shape[0]))
        if allowed.shape != (max_new_tokens, vocab):
            raise GenerateInputError(f"allowed mask {allowed.shape} must be [{vocab}] or [{max_new_tokens}, {vocab}]")
        if not bool(jnp.all(jnp.any(allowed, axis=1))):
            raise GenerateInputError("allowed mask leaves some step with no allowed token")
    if eos_id is not None and not 0 <= eos_id < vocab:
        raise GenerateInputError(f"eos_id {eos_id} is outside the vocabulary of {vocab}")
    graphdef, state = nnx.split(model)
    return _generate(
        graphdef, state, jnp.asarray(embeds), jnp.asarray(valid, bool),
        jax.random.key(0) if key is None else key, jnp.float32(max(temperature, 1e-6)), allowed,
        max_new_tokens=max_new_tokens, cache_size=cache_size, greedy=greedy, eos_id=eos_id,
        return_logits=return_logits,
    )

"""Autoregressive generation for ``Qwen2``: one jitted prefill + KV-cache decode loop, static shapes.

The prompt is given as embeddings (a VLA prefills image patches and text) with a ``valid`` mask, so
right-padded prompts of different lengths share a batch. Each row continues from its own last valid
token; its new tokens take RoPE positions ``length, length + 1, ...``. Decoding is greedy at
temperature 0, otherwise categorical sampling; an optional allowed-token mask (per step or shared)
constrains the choice, e.g. to the 256 action ids.

A ``TokenFSM`` instead makes the allowed set depend on what was generated (a grammar): each row carries a
state, the state's row of ``allowed`` masks the choice and ``next_state`` moves it on. The tables are over a
sub-vocabulary ``vocab [U]`` of the ids the machine can emit, so with a tied output projection only those U
rows of the embedding are scored per step (the full ``[V]`` logits are never formed). The loop is a
``lax.while_loop`` that stops once every row is in a final state.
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
    finished: jax.Array | None = None  # bool [B]: row reached a final state of the FSM (FSM decoding only)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TokenFSM:
    """A finite-state constraint over a sub-vocabulary: in state ``s`` choose ``u`` with ``allowed[s, u]``, emit
    ``vocab[u]``, go to ``next_state[s, u]``; generation of a row ends when it enters a state with ``final``."""

    vocab: jax.Array  # int32 [U]: the ids the machine can emit
    allowed: jax.Array  # bool [S, U]
    next_state: jax.Array  # int32 [S, U]
    final: jax.Array  # bool [S]
    # Forced chains (derived by from_numpy): when every live row stands at a run of >= W forced ids (states that
    # allow exactly one id), W of them are fed in one model call instead of W single-token steps.
    chain_tokens: jax.Array | None = None  # int32 [S, W]: the first W forced ids from each state (if chain_len == W)
    chain_len: jax.Array | None = None  # int32 [S]: consecutive forced states starting at s, capped at W
    chain_end: jax.Array | None = None  # int32 [S]: the state after the first W forced ids

    @classmethod
    def from_numpy(cls, vocab, allowed, next_state, final, *, chain_width: int | None = None) -> TokenFSM:
        """Checked tables -> device arrays. Raises ``GenerateInputError`` on inconsistent tables.

        ``chain_width`` W: forced runs of at least W ids are fed W at a time (default: the longest run; a grammar
        passes the length of the run every output goes through, e.g. a fixed header)."""
        vocab, allowed = np.asarray(vocab), np.asarray(allowed, bool)
        next_state, final = np.asarray(next_state), np.asarray(final, bool)
        states = final.shape[0] if final.ndim == 1 else -1
        if vocab.ndim != 1 or allowed.shape != (states, vocab.shape[0]) or next_state.shape != allowed.shape:
            raise GenerateInputError(f"TokenFSM tables need vocab [U], allowed/next_state [S, U], final [S]; got "
                                     f"{vocab.shape}, {allowed.shape}, {next_state.shape}, {final.shape}")
        if vocab.size == 0 or vocab.min() < 0:
            raise GenerateInputError("TokenFSM vocab must be non-empty token ids >= 0")
        if next_state.min() < 0 or next_state.max() >= states:
            raise GenerateInputError(f"TokenFSM next_state must lie in [0, {states})")
        dead = np.flatnonzero(~final & ~allowed.any(axis=1))
        if dead.size:
            raise GenerateInputError(f"TokenFSM state {int(dead[0])} is not final and allows no token")
        chain_tokens, chain_len, chain_end = _forced_chains(vocab, allowed, next_state, final, chain_width)
        chains = {}
        if chain_tokens.shape[1] >= 2:
            chains = dict(chain_tokens=jnp.asarray(chain_tokens), chain_len=jnp.asarray(chain_len),
                          chain_end=jnp.asarray(chain_end))
        return cls(vocab=jnp.asarray(vocab, jnp.int32), allowed=jnp.asarray(allowed),
                   next_state=jnp.asarray(next_state, jnp.int32), final=jnp.asarray(final), **chains)

    @property
    def num_states(self) -> int:
        return int(self.final.shape[0])


def _forced_chains(vocab, allowed, next_state, final, width: int | None = None):
    """Per state: the first W ids of the run of forced states (exactly one allowed id) starting there, the run's
    length capped at W, and the state after those W ids. W = ``width`` or the longest run."""
    states = allowed.shape[0]
    forced = ~final & (allowed.sum(axis=1) == 1)
    only = np.argmax(allowed, axis=1)
    runs = []
    for s in range(states):
        ids, visited, state = [], [], s
        while forced[state] and state not in visited:
            visited.append(state)
            ids.append(int(vocab[only[state]]))
            state = int(next_state[state, only[state]])
        runs.append((ids, visited + [state]))
    longest = max((len(ids) for ids, _ in runs), default=0)
    width = longest if width is None else int(width)
    if width < 0:
        raise GenerateInputError(f"chain_width must be >= 0, got {width}")
    tokens = np.zeros((states, max(width, 1)), np.int32)
    length = np.zeros(states, np.int32)
    end = np.arange(states, dtype=np.int32)
    for s, (ids, path) in enumerate(runs):
        # A chain is taken whole and then one more id is chosen at its end state: a run that reaches a final state
        # within W ids is no chain (it would choose past the end); it is decoded step by step.
        usable = len(ids) >= width > 0 and not final[path[width]]
        length[s] = width if usable else min(len(ids), max(width - 1, 0))
        if usable:
            tokens[s] = ids[:width]
            end[s] = path[width]
    return tokens, length, end


def candidate_logits(model: Qwen2, hidden: jax.Array, ids: jax.Array) -> jax.Array:
    """float32 ``[..., U]`` equal to ``model.logits(hidden)[..., ids]``; with a tied head only those U embedding
    rows are multiplied (the same products as ``Embed.attend``)."""
    if model.cfg.tie_embeddings:
        rows = model.embed(ids[None])[0]
        return jnp.einsum("...d,ud->...u", hidden.astype(rows.dtype), rows, preferred_element_type=jnp.float32)
    return jnp.take(model.logits(hidden[..., None, :])[..., 0, :], ids, axis=-1)


def _choose(logits: jax.Array, allowed: jax.Array | None, key: jax.Array, temperature: jax.Array, greedy: bool):
    if allowed is not None:
        logits = jnp.where(allowed[None, :], logits, -jnp.inf)
    if greedy:
        return jnp.argmax(logits, axis=-1).astype(jnp.int32)
    return jax.random.categorical(key, logits / temperature, axis=-1).astype(jnp.int32)


def _choose_fsm(cand: jax.Array, fsm: TokenFSM, state: jax.Array, key: jax.Array, temperature: jax.Array,
                greedy: bool) -> tuple[jax.Array, jax.Array]:
    """Pick within the state's allowed row of the sub-vocabulary: (token ids [B], next states [B])."""
    masked = jnp.where(fsm.allowed[state], cand, -jnp.inf)
    if greedy:
        column = jnp.argmax(masked, axis=-1)
    else:
        column = jax.random.categorical(key, masked / temperature, axis=-1)
    return fsm.vocab[column], fsm.next_state[state, column]


def decode_fsm(model: Qwen2, embeds: jax.Array, valid: jax.Array, key: jax.Array, temperature: jax.Array,
               fsm: TokenFSM, start_states: jax.Array, *, max_new_tokens: int, cache_size: int, greedy: bool,
               return_logits: bool = False) -> GenerateOutput:
    """The FSM-constrained decode, traceable inside a caller's jit (the policy fuses it with the vision towers).

    Rows advance in lockstep; a row that reached a final state emits -1 from then on and the loop ends when all
    rows have (or after ``max_new_tokens``). ``num_tokens`` counts each row's tokens up to its final state.
    """
    batch = embeds.shape[0]
    lengths = jnp.sum(valid, axis=1).astype(jnp.int32)
    hidden, cache = model(embeds, positions_from_valid(valid), valid, cache=model.init_cache(batch, cache_size))
    last = hidden[jnp.arange(batch), jnp.maximum(lengths - 1, 0)]
    keys = jax.random.split(key, max_new_tokens)

    def score(h):  # h [B, D] -> (candidate logits [B, U], full logits [B, V] or None)
        if return_logits:
            full = model.logits(h[:, None])[:, 0]
            return jnp.take(full, fsm.vocab, axis=-1), full
        return candidate_logits(model, h, fsm.vocab), None

    cand, full = score(last)
    first, state = _choose_fsm(cand, fsm, start_states, keys[0], temperature, greedy)
    tokens = jnp.full((batch, max_new_tokens), -1, jnp.int32).at[:, 0].set(first)
    logits = None
    if return_logits:
        logits = jnp.zeros((batch, max_new_tokens, full.shape[-1]), jnp.float32).at[:, 0].set(full)
    carry = (jnp.int32(1), cache, first, state, fsm.final[state], tokens, jnp.ones((batch,), jnp.int32), logits)

    def cond(carry):
        t, done = carry[0], carry[4]
        return (t < max_new_tokens) & ~jnp.all(done)

    def step(carry):
        """One token: feed the previous id, choose the next."""
        t, cache, prev, state, done, tokens, count, logits = carry
        ones = jnp.ones((batch, 1), bool)
        hidden, cache = model(model.embed(jnp.maximum(prev, 0)[:, None]), (lengths + t - 1)[:, None], ones,
                              cache=cache)
        cand, full = score(hidden[:, 0])
        token, nxt = _choose_fsm(cand, fsm, state, keys[t], temperature, greedy)
        token = jnp.where(done, -1, token)
        state = jnp.where(done, state, nxt)
        tokens = tokens.at[:, t].set(token)
        if return_logits:
            logits = logits.at[:, t].set(full)
        count = count + (~done).astype(jnp.int32)
        return t + 1, cache, token, state, done | fsm.final[state], tokens, count, logits

    width = 0 if fsm.chain_tokens is None else fsm.chain_tokens.shape[1]

    def chain_step(carry):
        """Every live row sits at the start of a W-long forced run: feed the previous id and the W forced ids in
        one call, emit them, and choose the id after them from the last position (W + 1 tokens for one pass)."""
        t, cache, prev, state, done, tokens, count, logits = carry
        forced = fsm.chain_tokens[state]  # [B, W]
        fed = jnp.concatenate([jnp.maximum(prev, 0)[:, None], forced], axis=1)
        positions = (lengths + t - 1)[:, None] + jnp.arange(width + 1, dtype=jnp.int32)[None]
        hidden, cache = model(model.embed(fed), positions, jnp.ones((batch, width + 1), bool), cache=cache)
        after = fsm.chain_end[state]
        cand, full = score(hidden[:, -1])
        token, nxt = _choose_fsm(cand, fsm, after, keys[t + width], temperature, greedy)
        emitted = jnp.where(done[:, None], -1, jnp.concatenate([forced, token[:, None]], axis=1))
        tokens = jax.lax.dynamic_update_slice(tokens, emitted, (0, t))
        if return_logits:
            every = model.logits(hidden)  # [B, W + 1, V]: position i predicts token t + i
            logits = jax.lax.dynamic_update_slice(logits, every, (0, t, 0))
        state = jnp.where(done, state, nxt)
        count = count + (width + 1) * (~done).astype(jnp.int32)
        return t + width + 1, cache, emitted[:, -1], state, done | fsm.final[state], tokens, count, logits

    def body(carry):
        if width < 2:
            return step(carry)
        t, state, done = carry[0], carry[3], carry[4]
        at_chain = jnp.all(done | (fsm.chain_len[state] == width)) & (t + width < max_new_tokens)
        return jax.lax.cond(at_chain, chain_step, step, carry)

    _, _, _, _, done, tokens, count, logits = jax.lax.while_loop(cond, body, carry)
    return GenerateOutput(tokens=tokens, num_tokens=count, logits=logits, finished=done)


@functools.partial(jax.jit, static_argnames=("graphdef", "max_new_tokens", "cache_size", "greedy", "return_logits"))
def _generate_fsm(graphdef, state, embeds, valid, key, temperature, fsm, start_states, *, max_new_tokens, cache_size,
                  greedy, return_logits):
    return decode_fsm(nnx.merge(graphdef, state), embeds, valid, key, temperature, fsm, start_states,
                      max_new_tokens=max_new_tokens, cache_size=cache_size, greedy=greedy,
                      return_logits=return_logits)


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
    fsm: TokenFSM | None = None,
    start_states: jax.Array | np.ndarray | None = None,
) -> GenerateOutput:
    """Continue each prompt row by ``max_new_tokens`` tokens.

    ``embeds`` float ``[B, L, D]`` and ``valid`` bool ``[B, L]`` (right padding); ``allowed`` bool ``[V]``
    or ``[max_new_tokens, V]``; ``key`` is required when ``temperature > 0``; ``cache_size`` defaults to
    ``L + max_new_tokens``. With ``fsm`` (and ``start_states`` int ``[B]``, default state 0) the choice follows
    the machine instead of ``allowed``/``eos_id``, ``max_new_tokens`` is the cap, and slots after a row's final
    state hold -1.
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
    if fsm is not None:
        if allowed is not None or eos_id is not None:
            raise GenerateInputError("fsm replaces allowed and eos_id; pass only one of them")
        if int(jnp.max(fsm.vocab)) >= vocab:
            raise GenerateInputError(f"TokenFSM vocab holds ids outside the vocabulary of {vocab}")
        batch = embeds.shape[0]
        start_states = np.zeros(batch, np.int32) if start_states is None else np.asarray(start_states, np.int32)
        if start_states.shape != (batch,) or start_states.min() < 0 or start_states.max() >= fsm.num_states:
            raise GenerateInputError(f"start_states must be [{batch}] states in [0, {fsm.num_states}), got "
                                     f"{start_states.tolist()}")
        if bool(np.asarray(fsm.final)[start_states].any()):
            raise GenerateInputError(f"start_states {start_states.tolist()} include a final state")
        graphdef, state = nnx.split(model)
        return _generate_fsm(
            graphdef, state, jnp.asarray(embeds), jnp.asarray(valid, bool),
            jax.random.key(0) if key is None else key, jnp.float32(max(temperature, 1e-6)), fsm,
            jnp.asarray(start_states), max_new_tokens=max_new_tokens, cache_size=cache_size, greedy=greedy,
            return_logits=return_logits,
        )
    elif start_states is not None:
        raise GenerateInputError("start_states needs an fsm")
    graphdef, state = nnx.split(model)
    return _generate(
        graphdef, state, jnp.asarray(embeds), jnp.asarray(valid, bool),
        jax.random.key(0) if key is None else key, jnp.float32(max(temperature, 1e-6)), allowed,
        max_new_tokens=max_new_tokens, cache_size=cache_size, greedy=greedy, eos_id=eos_id,
        return_logits=return_logits,
    )

"""Constrained decoding: the second of the policy's three parts (``inputs`` -> this -> ``outputs``).

Why one jitted program: vision towers, projector, prefill and the FSM-constrained KV-cached decode
(``models.generate.decode_fsm`` with the tables of ``policy.grammar``) run as a single XLA program with static
shapes, compiled once per (prompt width, batch size, greedy/sampling) and shared by every policy of the same model
graph, so a control step costs one dispatch. The grammar makes every output a valid motion phrase and 7 valid
action ids; its longest path is the decode cap, so a row that does not finish means a broken machine.
"""

from __future__ import annotations

import functools
import itertools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from motionvla_jax.models.generate import decode_fsm
from motionvla_jax.policy.grammar import GrammarError, MotionGrammar
from motionvla_jax.policy.inputs import ModelInputs


def _policy_step(graphdef, state, images, tokens, lengths, start_states, fsm, key, temperature, wrist_images=None,
                 proprio=None, *, max_new_tokens, cache_size, greedy):
    """Vision towers + projector + prefill + FSM decode as one program (wrist images / proprio: None when unused)."""
    model = nnx.merge(graphdef, state)
    embeds, valid = model.prefill_embeds(images, tokens, lengths, wrist_images, proprio)
    out = decode_fsm(model.llm, embeds, valid, key, temperature, fsm, start_states,
                     max_new_tokens=max_new_tokens, cache_size=cache_size, greedy=greedy)
    return out.tokens, out.num_tokens, out.finished


@functools.lru_cache(maxsize=64)
def _program(graphdef, max_new_tokens: int, cache_size: int, greedy: bool):
    """The jitted step for one model graph and decode shape, shared by every policy of that graph (one compile)."""
    return jax.jit(functools.partial(_policy_step, graphdef, max_new_tokens=max_new_tokens, cache_size=cache_size,
                                     greedy=greedy))


class Decoder:
    """``decoder(inputs, temperature) -> (tokens [B, N], counts [B])`` under ``grammar``; a fresh key each call."""

    def __init__(self, model, grammar: MotionGrammar, *, seed: int = 0):
        # The cap is the longest path from the motion start even for action_only: the while loop stops at the
        # final state anyway, and finetune / action_only policies of one model then share one compiled program.
        self.max_new_tokens = grammar.max_new_tokens("motion")
        self.num_patches = int(model.config.num_patches)
        self._fsm = grammar.fsm()
        self._graphdef, self._state = nnx.split(model)
        self._programs: dict[tuple[int, bool], Any] = {}
        self._base_key = jax.random.key(seed)
        self._calls = itertools.count()

    def __call__(self, inputs: ModelInputs, temperature: float) -> tuple[np.ndarray, np.ndarray]:
        key = jax.random.fold_in(self._base_key, next(self._calls))
        as_device = lambda a: None if a is None else jnp.asarray(a)  # noqa: E731
        out_tokens, counts, finished = self.program(inputs.width, temperature == 0.0)(
            self._state, jnp.asarray(inputs.pixels), jnp.asarray(inputs.tokens), jnp.asarray(inputs.lengths),
            jnp.asarray(inputs.starts), self._fsm, key, jnp.float32(max(temperature, 1e-6)),
            as_device(inputs.wrist), as_device(inputs.proprio))
        out_tokens, counts, finished = np.asarray(out_tokens), np.asarray(counts), np.asarray(finished)
        if not finished.all():  # the cap is the grammar's longest path, so this means a broken machine
            raise GrammarError(f"decoding did not finish within {self.max_new_tokens} tokens: {out_tokens.tolist()}")
        return out_tokens, counts

    def program(self, width: int, greedy: bool):
        key = (width, greedy)
        if key not in self._programs:
            cache_size = self.num_patches + width + self.max_new_tokens - 1
            self._programs[key] = _program(self._graphdef, self.max_new_tokens, cache_size, greedy)
        return self._programs[key]

    def compiled_programs(self) -> int:
        """Programs compiled so far: one per (prompt bucket, batch size, greedy/sampling), shared with other policies
        of the same model graph and grammar."""
        return sum(program._cache_size() for program in set(self._programs.values()))

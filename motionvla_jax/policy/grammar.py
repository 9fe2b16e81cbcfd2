"""The output grammar of a MotionVLA checkpoint as a token finite-state machine: motion phrase, header, 7 actions.

Why a machine over token ids: the model's free choice could spell a phrase the labeler never writes, skip the
assistant header or emit a non-action id where an action belongs. Restricting every decoding step to what the grammar
allows makes each output parseable by construction, and costs one table lookup per step.

The machine is built from the real tokenizer and the same prompt pieces as training (``tokens.PromptBuilder``):

* a trie over ``tokenizer.encode(text)`` of all 729 motion phrases (``motion.text``), exactly the ids the training
  prompt holds between ``<|im_start|>motion\\n`` and ``<|im_end|>``; a node where a phrase ends also allows
  ``<|im_end|>`` (a phrase may be the prefix of a longer one: "move forward" / "move forward left");
* after ``<|im_end|>`` the forced ``\\n`` and ``<|im_start|>assistant\\n`` (one allowed id per state);
* ``action_dim`` states that each allow the 256 action ids, then a final state.

For a ``pretrain`` checkpoint the machine ends after the motion's ``<|im_end|>``; ``action_only`` starts at the first
action state. Tables are over a sub-vocabulary (the ids the machine can ever emit), so the decoder scores only those
rows of the output projection: ``allowed[S, U]``, ``next_state[S, U]``, ``final[S]``, ``vocab[U]``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from motionvla_jax.models.generate import TokenFSM
from motionvla_jax.motion.text import CODE_FIELDS, text_to_code
from motionvla_jax.motion.errors import MotionInputError
from motionvla_jax.tokens import ActionTokenizer, PromptBuilder


class GrammarError(ValueError):
    """A motion text outside the grammar, or generated ids the grammar cannot parse."""


@dataclasses.dataclass(frozen=True)
class MotionGrammar:
    """Host-side grammar tables plus what the policy needs to parse and to build override prompts."""

    fsm_tables: dict  # numpy arrays: vocab [U], allowed [S, U], next_state [S, U], final [S]
    motion_start: int  # state at <|im_start|>motion\n (root of the motion trie)
    action_start: int | None  # state at the first action id (None for a motion-only grammar)
    final_state: int
    motion_ids: dict  # tuple of ids -> motion text
    action_dim: int
    max_motion_tokens: int  # longest phrase in tokens (without <|im_end|>)
    tail_ids: tuple[int, ...]  # forced ids after <|im_end|>: "\n<|im_start|>assistant\n"
    im_end: int

    @property
    def num_states(self) -> int:
        return int(self.fsm_tables["allowed"].shape[0])

    def fsm(self) -> TokenFSM:
        """Device tables; the forced assistant header (after ``<|im_end|>``) is fed in one call."""
        width = len(self.tail_ids) if self.action_start is not None else None
        return TokenFSM.from_numpy(**self.fsm_tables, chain_width=width)

    def max_new_tokens(self, start: str) -> int:
        """Longest path from ``start`` ("motion" or "action") to the final state."""
        actions = 0 if self.action_start is None else self.action_dim
        if start == "action":
            return actions
        return self.max_motion_tokens + 1 + (len(self.tail_ids) + actions if self.action_start is not None else 0)

    def parse(self, ids, *, start: str) -> tuple[str | None, np.ndarray | None]:
        """Generated ids (up to the final state) -> (motion text or None, int32 action ids [action_dim] or None)."""
        ids = [int(i) for i in ids]
        motion = None
        if start == "motion":
            if self.im_end not in ids:
                raise GrammarError(f"generated ids have no <|im_end|> after the motion: {ids}")
            cut = ids.index(self.im_end)
            motion = self.motion_ids.get(tuple(ids[:cut]))
            if motion is None:
                raise GrammarError(f"generated motion ids {ids[:cut]} are not a motion phrase")
            ids = ids[cut + 1:]
            if self.action_start is None:
                return motion, None
            if tuple(ids[: len(self.tail_ids)]) != self.tail_ids:
                raise GrammarError(f"expected the assistant header {list(self.tail_ids)}, got "
                                   f"{ids[:len(self.tail_ids)]}")
            ids = ids[len(self.tail_ids):]
        if self.action_start is None:
            return motion, None
        actions = np.asarray(ids[: self.action_dim], np.int32)
        if actions.shape[0] != self.action_dim:
            raise GrammarError(f"expected {self.action_dim} action ids, got {actions.tolist()}")
        return motion, actions


def check_motion_text(text: str, *, field: str = "motion") -> str:
    """The motion text if the labeler can write it, else one ``GrammarError`` line naming ``field``."""
    if not isinstance(text, str):
        raise GrammarError(f"{field} must be a str, got {type(text).__name__}")
    try:
        text_to_code(text)
    except MotionInputError as err:
        raise GrammarError(f"{field}: {err}") from None
    if text != text.strip():
        raise GrammarError(f"{field}: {text!r} has surrounding whitespace; expected exactly a motion phrase")
    return text


def motion_texts() -> list[str]:
    """The 729 motion phrases in code-index order (x, y, z, tilt, rotate, gripper each in -1, 0, +1)."""
    import itertools

    from motionvla_jax.motion.text import code_to_text

    return [code_to_text(np.asarray(code)) for code in itertools.product((-1, 0, 1), repeat=len(CODE_FIELDS))]


def build_grammar(builder: PromptBuilder, *, with_actions: bool = True,
                  action_tokenizer: ActionTokenizer | None = None) -> MotionGrammar:
    """The machine for a checkpoint's stage: ``with_actions=False`` for ``pretrain`` (motion only)."""
    action_tokenizer = action_tokenizer or builder.action_tokenizer
    action_dim = builder.config.action_dim
    im_end = int(builder.im_end)
    tail = tuple(int(i) for i in np.concatenate([builder.newline, builder.headers["assistant"]]))

    # Trie over token ids. Node 0 is the root; edges[node] = {token id: child}; ends[node] = phrase ending there.
    edges: list[dict[int, int]] = [{}]
    ends: dict[int, str] = {}
    motion_ids: dict[tuple[int, ...], str] = {}
    longest = 0
    for text in motion_texts():
        ids = tuple(int(i) for i in builder._text(text))  # the ids the training prompt holds for this phrase
        if not ids or im_end in ids:
            raise GrammarError(f"motion phrase {text!r} tokenizes to {list(ids)}")
        if ids in motion_ids:
            raise GrammarError(f"motion phrases {motion_ids[ids]!r} and {text!r} share the ids {list(ids)}")
        motion_ids[ids] = text
        longest = max(longest, len(ids))
        node = 0
        for token in ids:
            if token not in edges[node]:
                edges.append({})
                edges[node][token] = len(edges) - 1
            node = edges[node][token]
        ends[node] = text

    # States after the trie: the tail (one per forced id), the action states, the final state.
    transitions: list[dict[int, int]] = [dict(e) for e in edges]
    after_motion = len(transitions)
    chain = list(tail) if with_actions else []
    for i, token in enumerate(chain):
        transitions.append({token: after_motion + i + 1})
    action_start = len(transitions) if with_actions else None
    action_ids = range(action_tokenizer.begin_id, action_tokenizer.end_id)
    if with_actions:
        for i in range(action_dim):
            nxt = action_start + i + 1
            transitions.append({token: nxt for token in action_ids})
    final_state = len(transitions)
    transitions.append({})
    end_target = after_motion if with_actions else final_state
    for node in ends:
        transitions[node][im_end] = end_target

    vocab = sorted({token for row in transitions for token in row})
    column = {token: j for j, token in enumerate(vocab)}
    states = len(transitions)
    allowed = np.zeros((states, len(vocab)), bool)
    next_state = np.full((states, len(vocab)), final_state, np.int32)
    for s, row in enumerate(transitions):
        for token, target in row.items():
            allowed[s, column[token]] = True
            next_state[s, column[token]] = target
    final = np.zeros(states, bool)
    final[final_state] = True
    allowed[final_state, 0] = True  # the absorbing final state keeps a legal (ignored) choice
    tables = dict(vocab=np.asarray(vocab, np.int32), allowed=allowed, next_state=next_state, final=final)
    return MotionGrammar(fsm_tables=tables, motion_start=0, action_start=action_start, final_state=final_state,
                         motion_ids=motion_ids, action_dim=action_dim, max_motion_tokens=longest, tail_ids=tail,
                         im_end=im_end)


def walk(grammar: MotionGrammar, ids, start: int) -> int:
    """Plain per-token reference walk of ``ids`` from state ``start``; raises ``GrammarError`` at an illegal id."""
    tables = grammar.fsm_tables
    column = {int(t): j for j, t in enumerate(tables["vocab"])}
    state = start
    for t, token in enumerate(ids):
        j = column.get(int(token))
        if j is None or not tables["allowed"][state, j] or tables["final"][state]:
            raise GrammarError(f"id {int(token)} at step {t} is not allowed in state {state}")
        state = int(tables["next_state"][state, j])
    return state

"""Tokens -> action and motion: the last of the policy's three parts (``inputs`` -> ``decode`` -> this).

Why its own module: the generated ids become results only through the training code's inverses, the grammar's
parse (motion phrase and 7 action ids), ``tokens.ActionTokenizer.decode`` (bin centres in [-1, 1]),
``data.normalize.unnormalize_actions`` with the ``unnorm_key`` dataset's statistics and ``motion.text_to_code``;
a reader checks the de-normalization here and nowhere else.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from motionvla_jax.data.normalize import unnormalize_actions
from motionvla_jax.motion.text import text_to_code
from motionvla_jax.policy.grammar import MotionGrammar
from motionvla_jax.tokens import ActionTokenizer


@dataclasses.dataclass(frozen=True)
class PolicyResult:
    action: np.ndarray | None  # float32 [7] de-normalized (None for a pretrain, motion-only checkpoint)
    motion: str  # the generated or overridden motion phrase; "" for an action_only checkpoint
    motion_code: np.ndarray | None  # int8 [6]
    action_ids: np.ndarray | None  # int32 [7]
    normalized: np.ndarray | None  # float32 [7] bin centres in [-1, 1]
    motion_overridden: bool
    timing: dict[str, float]


@dataclasses.dataclass(frozen=True)
class BatchResult:
    actions: np.ndarray | None  # float32 [B, 7]
    motions: list[str]
    motion_codes: np.ndarray | None  # int8 [B, 6]
    action_ids: np.ndarray | None  # int32 [B, 7]
    normalized: np.ndarray | None  # float32 [B, 7]
    overridden: np.ndarray  # bool [B]
    num_tokens: np.ndarray  # int32 [B] generated tokens per row
    timing: dict[str, float]

    def row(self, b: int) -> PolicyResult:
        pick = lambda a: None if a is None else a[b]  # noqa: E731
        return PolicyResult(action=pick(self.actions), motion=self.motions[b], motion_code=pick(self.motion_codes),
                            action_ids=pick(self.action_ids), normalized=pick(self.normalized),
                            motion_overridden=bool(self.overridden[b]), timing=self.timing)


def decode_outputs(grammar: MotionGrammar, action_tokenizer: ActionTokenizer, action_statistics: Mapping[str, Any],
                   tokens: np.ndarray, counts: np.ndarray, starts: Sequence[str], motions: Sequence[str | None], *,
                   generates_motion: bool, generates_actions: bool) -> BatchResult:
    """Generated ids [B, N] (``counts`` of them per row, decoded from ``starts``) -> the batch's results (no timing).
    A row with a motion override reports the override as its motion."""
    texts, action_ids = [], []
    for b, start in enumerate(starts):
        generated, actions = grammar.parse(tokens[b, : counts[b]], start=start)
        texts.append(motions[b] if motions[b] is not None else (generated or ""))
        action_ids.append(actions)
    overridden = np.asarray([m is not None for m in motions])
    codes = np.stack([text_to_code(t) for t in texts]) if generates_motion and all(texts) else None
    if not generates_actions:
        return BatchResult(None, texts, codes, None, None, overridden, counts, {})
    ids = np.stack(action_ids).astype(np.int32)
    normalized = action_tokenizer.decode(ids)
    actions = unnormalize_actions(normalized, action_statistics)
    return BatchResult(actions.astype(np.float32), texts, codes, ids, normalized.astype(np.float32), overridden,
                       counts, {})

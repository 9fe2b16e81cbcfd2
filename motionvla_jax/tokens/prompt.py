"""The paper's chat layout with a ``motion`` role, as token ids with a loss mask, for each training stage.

Layout (each turn ``<|im_start|>role\\n ... <|im_end|>\\n``)::

    system     You are Qwen, created by Alibaba Cloud. You are a helpful assistant.
    user       What action should the robot take to {instruction}?
    motion     {motion text}                      (absent in the "action_only" stage)
    assistant  {7 action tokens}                  (stages "finetune" and "action_only")

Loss masks (``mask[t]`` True when ``ids[t]`` is a target):

* ``pretrain``: the motion text and the motion turn's ``<|im_end|>``;
* ``finetune``: motion text, action tokens and both turns' ``<|im_end|>``;
* ``action_only`` (the paper's "w/o motion" baseline): action tokens and their ``<|im_end|>``.

The paper's prompt figure also colours the system and user turns' ``<|im_end|>`` as targets;
``PromptConfig.train_context_end_tokens=True`` includes them. It is off by default, a documented departure: at
inference those two tokens are part of the given prompt (``for_inference``) and never generated, and they follow a
fixed template, so the model learns nothing from them it uses; yet with a mean over targets they are 2 of only
about 5-10 targets of a stage-1 sample (motion text + its ``<|im_end|>``), which would take 20-40% of the loss's
weight away from the motion words. The ``\\n`` after each ``<|im_end|>`` is never a target.
Ids are concatenated per segment: text pieces are tokenized between the special tokens exactly where the tokenizer
itself would split a rendered string, and special/action ids are inserted directly.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from motionvla_jax.tokens.actions import ActionTokenizer
from motionvla_jax.tokens.qwen import QWEN

Stage = Literal["pretrain", "finetune", "action_only"]
STAGES: tuple[str, ...] = ("pretrain", "finetune", "action_only")
SYSTEM_TEXT = "You are Qwen, created by Alibaba Cloud. You are a helpful assistant."


class PromptError(ValueError):
    """Bad prompt input: unknown stage, empty instruction/motion, wrong number of action ids, overflow."""


@dataclasses.dataclass(frozen=True)
class PromptConfig:
    system: str = SYSTEM_TEXT
    question: str = "What action should the robot take to {instruction}?"
    lowercase_instruction: bool = True  # OpenVLA lowercases; instructions in RLDS vary in case
    train_context_end_tokens: bool = False  # also train on the system/user <|im_end|> (the paper's figure)
    action_dim: int = 7

    def __post_init__(self):
        if "{instruction}" not in self.question:
            raise ValueError(f"PromptConfig.question must contain '{{instruction}}', got {self.question!r}")
        if self.action_dim < 1:
            raise ValueError(f"PromptConfig.action_dim must be >= 1, got {self.action_dim}")


@dataclasses.dataclass(frozen=True)
class Prompt:
    ids: np.ndarray  # int32 [L]
    loss_mask: np.ndarray  # bool [L]

    def __len__(self) -> int:
        return int(self.ids.shape[0])


class PromptBuilder:
    """Builds ``Prompt``s with a given tokenizer; the constant pieces are tokenized once."""

    def __init__(self, tokenizer, config: PromptConfig = PromptConfig(),
                 action_tokenizer: ActionTokenizer = ActionTokenizer()):
        self.tokenizer = tokenizer
        self.config = config
        self.action_tokenizer = action_tokenizer
        self.im_start = tokenizer.convert_tokens_to_ids("<|im_start|>")
        self.im_end = tokenizer.convert_tokens_to_ids("<|im_end|>")
        if (self.im_start, self.im_end) != (QWEN.im_start, QWEN.im_end):
            raise PromptError(f"tokenizer has <|im_start|>/<|im_end|> at {self.im_start}/{self.im_end}, "
                              f"expected {QWEN.im_start}/{QWEN.im_end}")
        self.newline = self._text("\n")
        self.headers = {role: self._header(role) for role in ("system", "user", "motion", "assistant")}
        self.system_turn = self._turn("system", self._text(config.system), train_end=config.train_context_end_tokens)

    def _text(self, text: str) -> np.ndarray:
        return np.asarray(self.tokenizer.encode(text, add_special_tokens=False), dtype=np.int32)

    def _header(self, role: str) -> np.ndarray:
        return np.concatenate([[self.im_start], self._text(f"{role}\n")]).astype(np.int32)

    def _turn(self, role: str, content: np.ndarray, *, train_content: bool = False,
              train_end: bool = False) -> Prompt:
        header = self.headers[role]
        ids = np.concatenate([header, content, [self.im_end], self.newline]).astype(np.int32)
        mask = np.concatenate([np.zeros(len(header), bool), np.full(len(content), train_content), [train_end],
                               np.zeros(len(self.newline), bool)])
        return Prompt(ids, mask)

    def _user_turn(self, instruction: str) -> Prompt:
        if not instruction or not instruction.strip():
            raise PromptError("instruction is empty")
        instruction = instruction.strip()
        if self.config.lowercase_instruction:
            instruction = instruction.lower()
        return self._turn("user", self._text(self.config.question.format(instruction=instruction)),
                          train_end=self.config.train_context_end_tokens)

    def build(self, instruction: str, stage: Stage, *, motion: str | None = None,
              action_ids: np.ndarray | None = None) -> Prompt:
        """The full training sequence of one step for ``stage``."""
        if stage not in STAGES:
            raise PromptError(f"unknown stage {stage!r}; expected one of {STAGES}")
        turns = [self.system_turn, self._user_turn(instruction)]
        if stage in ("pretrain", "finetune"):
            if motion is None or not motion.strip():
                raise PromptError(f"stage {stage!r} needs a non-empty motion text")
            turns.append(self._turn("motion", self._text(motion), train_content=True, train_end=True))
        if stage in ("finetune", "action_only"):
            if action_ids is None:
                raise PromptError(f"stage {stage!r} needs action_ids")
            action_ids = np.asarray(action_ids, dtype=np.int32).reshape(-1)
            if action_ids.shape[0] != self.config.action_dim or not self.action_tokenizer.is_action(action_ids).all():
                raise PromptError(f"expected {self.config.action_dim} action token ids in "
                                  f"[{self.action_tokenizer.begin_id}, {self.action_tokenizer.end_id}), got "
                                  f"{action_ids.tolist()}")
            turns.append(self._turn("assistant", action_ids, train_content=True, train_end=True))
        return Prompt(np.concatenate([t.ids for t in turns]), np.concatenate([t.loss_mask for t in turns]))

    def chat(self, turns: list[tuple[str, str]], *, train_roles: tuple[str, ...] = ("assistant",)) -> Prompt:
        """A plain conversation (the VLM stage's LLaVA data) in the same chat layout: the system turn, then
        ``(role, text)`` turns with role ``user`` or ``assistant``; the content and ``<|im_end|>`` of the
        ``train_roles`` turns are the targets."""
        parts = [self.system_turn]
        for role, text in turns:
            if role not in ("user", "assistant"):
                raise PromptError(f"chat turn role must be 'user' or 'assistant', got {role!r}")
            train = role in train_roles
            parts.append(self._turn(role, self._text(text), train_content=train, train_end=train))
        return Prompt(np.concatenate([t.ids for t in parts]), np.concatenate([t.loss_mask for t in parts]))

    def for_inference(self, instruction: str, stage: Stage = "finetune") -> np.ndarray:
        """Prompt ids up to and including the header the model continues from: ``<|im_start|>motion\\n``, or
        ``<|im_start|>assistant\\n`` for the ``action_only`` baseline."""
        if stage not in STAGES:
            raise PromptError(f"unknown stage {stage!r}; expected one of {STAGES}")
        role = "assistant" if stage == "action_only" else "motion"
        return np.concatenate([self.system_turn.ids, self._user_turn(instruction).ids, self.headers[role]])


def prompt_for_inference(tokenizer, instruction: str, stage: Stage = "finetune",
                         config: PromptConfig = PromptConfig()) -> np.ndarray:
    """int32 ids up to and including ``<|im_start|>motion\\n`` (``assistant`` for ``action_only``)."""
    return PromptBuilder(tokenizer, config).for_inference(instruction, stage)


@dataclasses.dataclass(frozen=True)
class PaddedPrompts:
    tokens: np.ndarray  # int32 [B, L], right-padded with pad_id
    lengths: np.ndarray  # int32 [B], valid tokens per row (attention comes from here)
    loss_mask: np.ndarray  # bool [B, L]
    num_truncated: int  # rows that were cut to fit L


def pad_prompts(prompts: list[Prompt], length: int, *, pad_id: int = QWEN.pad,
                on_overflow: Literal["error", "truncate"] = "error") -> PaddedPrompts:
    """Right-pad (or cut, counted) prompts to ``length``. ``on_overflow="error"`` raises ``PromptError``."""
    if on_overflow not in ("error", "truncate"):
        raise PromptError(f"on_overflow must be 'error' or 'truncate', got {on_overflow!r}")
    if length < 1:
        raise PromptError(f"length must be >= 1, got {length}")
    tokens = np.full((len(prompts), length), pad_id, dtype=np.int32)
    mask = np.zeros((len(prompts), length), dtype=bool)
    lengths = np.zeros(len(prompts), dtype=np.int32)
    truncated = 0
    for row, prompt in enumerate(prompts):
        n = len(prompt)
        if n > length:
            if on_overflow == "error":
                raise PromptError(f"prompt {row} has {n} tokens, more than the sequence length {length}")
            truncated += 1
            n = length
        tokens[row, :n] = prompt.ids[:n]
        mask[row, :n] = prompt.loss_mask[:n]
        lengths[row] = n
    return PaddedPrompts(tokens, lengths, mask, truncated)

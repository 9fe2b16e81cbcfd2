"""Observation -> model inputs: the first of the policy's three parts (then ``decode``, then ``outputs``).

Why its own module: inference is only correct if it repeats training's preprocessing exactly, and this is the one
place a reader checks that. The image goes through ``data.augment`` (the pipeline's evaluation path: resize, or the
training crop's centre + resize), the raw proprio vector through ``data.normalize`` with the dataset's ``state``
statistics (as ``data/records.py`` does), the prompt through ``tokens.PromptBuilder`` with the checkpoint's prompt
config. ``InputPreparer.row`` validates and prepares one request once (a ``Row``), so a caller that checks requests
one by one (the server) hands the prepared rows straight to decoding; ``stack`` pads rows into the static shapes
of one compiled program.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from motionvla_jax.data import augment as image_ops
from motionvla_jax.data.normalize import normalize_actions
from motionvla_jax.policy.grammar import GrammarError, check_motion_text
from motionvla_jax.tokens import QWEN, PromptError


class PolicyInputError(ValueError):
    """A bad argument to the policy: names the argument (image, instruction, motion, unnorm_key, ...)."""


def select_statistics(statistics: Mapping[str, Any], unnorm_key: str | None) -> tuple[str, Mapping[str, Any]]:
    """(key, action statistics) of the dataset whose scale the policy de-normalizes with."""
    keys = sorted(statistics)
    if not keys:
        raise PolicyInputError("unnorm_key: the checkpoint holds no dataset statistics")
    if unnorm_key is None:
        if len(keys) > 1:
            raise PolicyInputError(f"unnorm_key: the checkpoint holds statistics of {keys}; pass one of them")
        unnorm_key = keys[0]
    if unnorm_key not in statistics:
        raise PolicyInputError(f"unnorm_key: {unnorm_key!r} is not in the checkpoint's statistics {keys}")
    entry = statistics[unnorm_key]
    action = entry.get("action", entry) if isinstance(entry, Mapping) else None
    if not isinstance(action, Mapping) or not {"q01", "q99"} <= set(action):
        raise PolicyInputError(f"unnorm_key: statistics of {unnorm_key!r} lack action q01/q99")
    return unnorm_key, action


def center_crop_params(config: image_ops.AugmentConfig) -> image_ops.AugmentParams:
    """The training crop's size (area ``crop_scale``, aspect ``crop_ratio``) placed at the centre."""
    h = math.sqrt(config.crop_scale / config.crop_ratio)
    w = math.sqrt(config.crop_scale * config.crop_ratio)
    box = ((1 - w) / 2, (1 - h) / 2, (1 + w) / 2, (1 + h) / 2)
    return dataclasses.replace(image_ops.IDENTITY, crop=box)


@dataclasses.dataclass(frozen=True)
class Fields:
    """The names a request's parts go by in error lines (``Fields.at(b)`` for row b of a batch)."""

    image: str = "image"
    instruction: str = "instruction"
    motion: str = "motion"
    wrist_image: str = "wrist_image"
    state: str = "state"

    @classmethod
    def at(cls, b: int) -> Fields:
        return cls(f"images[{b}]", f"instructions[{b}]", f"motions[{b}]", f"wrist_images[{b}]", f"states[{b}]")


@dataclasses.dataclass(frozen=True)
class Row:
    """One validated, prepared request: what the model sees for it and where its decoding starts."""

    pixels: np.ndarray  # uint8 [S, S, 3]
    wrist: np.ndarray | None  # uint8 [S, S, 3] where the checkpoint sees a wrist camera
    proprio: np.ndarray | None  # float32 [state_dim] normalized, where the checkpoint takes a state
    prompt: np.ndarray  # int32 [T], T <= prompt_len
    motion: str | None  # the checked motion override (None: the model generates it)
    start: str  # "motion" or "action": the grammar state decoding starts from


@dataclasses.dataclass(frozen=True)
class ModelInputs:
    """Rows stacked and right-padded to one static prompt width."""

    pixels: np.ndarray  # uint8 [B, S, S, 3]
    wrist: np.ndarray | None
    proprio: np.ndarray | None
    tokens: np.ndarray  # int32 [B, width]
    lengths: np.ndarray  # int32 [B]
    starts: np.ndarray  # int32 [B] grammar start states
    width: int


class InputPreparer:
    """Checks and prepares requests for one checkpoint (its image size and crop, state statistics, prompt code)."""

    def __init__(self, *, image_size: int, crop: image_ops.AugmentParams | None, wrist_camera: bool, state_dim: int,
                 state_statistics: Mapping[str, Any] | None, builder, grammar, stage: str, skip_motion: bool,
                 prompt_len: int, prompt_bucket: int):
        self.image_size, self.crop = int(image_size), crop
        self.wrist_camera, self.state_dim, self.state_statistics = bool(wrist_camera), int(state_dim), state_statistics
        self.builder, self.grammar, self.stage, self.skip_motion = builder, grammar, stage, bool(skip_motion)
        self.generates_motion, self.generates_actions = stage != "action_only", stage != "pretrain"
        self.prompt_len, self.prompt_bucket = int(prompt_len), int(prompt_bucket)

    def prepare_image(self, image, *, field: str = "image") -> np.ndarray:
        """uint8 [H, W, 3] -> uint8 [S, S, 3], the pipeline's evaluation path (resize, or centre crop + resize)."""
        array = np.asarray(image)
        if array.dtype != np.uint8 or array.ndim != 3 or array.shape[-1] != 3 or min(array.shape[:2]) < 1:
            raise PolicyInputError(f"{field} must be uint8 [H, W, 3], got {array.dtype} {list(array.shape)}")
        return image_ops.prepare_image(image_ops.decode_image(np.ascontiguousarray(array)), self.image_size,
                                       self.crop)

    def prepare_state(self, state, *, field: str = "state") -> np.ndarray:
        """The raw proprio vector [S] -> float32 [S] normalized with the training statistics (as the pipeline does)."""
        array = np.asarray(state)
        if array.ndim != 1 or array.shape[0] != self.state_dim or array.dtype.kind not in "fiu":
            raise PolicyInputError(f"{field} must be a numeric [{self.state_dim}] vector (the dataset's proprio "
                                   f"state), got {array.dtype} {list(array.shape)}")
        if not np.all(np.isfinite(array)):
            raise PolicyInputError(f"{field} holds non-finite values {array.tolist()}")
        return normalize_actions(array.astype(np.float32), self.state_statistics)

    def check_observation(self, wrist_image, state, *, wrist_field: str = "wrist_image",
                          state_field: str = "state") -> None:
        """The optional inputs this checkpoint needs are present (inputs it does not use are ignored)."""
        if self.wrist_camera and wrist_image is None:
            raise PolicyInputError(f"{wrist_field} is required: this checkpoint sees a wrist camera")
        if self.state_dim and state is None:
            raise PolicyInputError(f"{state_field} is required: this checkpoint takes a {self.state_dim}-D "
                                   "proprio state")

    def prompt_ids(self, instruction: str, motion: str | None = None, *, field: str = "instruction") -> np.ndarray:
        """The prompt the model continues, built by the training prompt code."""
        if not isinstance(instruction, str):
            raise PolicyInputError(f"{field} must be a str, got {type(instruction).__name__}")
        try:
            if motion is None:
                return self.builder.for_inference(instruction, "action_only" if self.skip_motion else self.stage)
            # system + user + motion turns exactly as training writes them, then the assistant header
            turns = self.builder.build(instruction, "pretrain", motion=motion).ids
            return np.concatenate([turns, self.builder.headers["assistant"]]).astype(np.int32)
        except PromptError as err:
            raise PolicyInputError(f"{field}: {err}") from None

    def checked_prompt(self, instruction: str, motion: str | None = None, *, field: str = "instruction") -> np.ndarray:
        """``prompt_ids`` that also fit this policy's static ``prompt_len``."""
        ids = self.prompt_ids(instruction, motion, field=field)
        if len(ids) > self.prompt_len:
            raise PolicyInputError(f"{field}: the prompt has {len(ids)} tokens, more than this policy's "
                                   f"prompt_len={self.prompt_len}")
        return ids

    def check_motion(self, motion, row: int | None = None, *, field: str | None = None) -> str | None:
        """The motion override if valid for this checkpoint (None for no override); else ``PolicyInputError``."""
        where = field or ("motion" if row is None else f"motions[{row}]")
        if motion is None or (isinstance(motion, str) and motion == ""):
            return None
        if not self.generates_motion:
            raise PolicyInputError(f"{where}: this {self.stage} checkpoint does not condition on motion text")
        if not self.generates_actions:
            raise PolicyInputError(f"{where}: a pretrain checkpoint only generates motion; nothing to condition")
        try:
            return check_motion_text(motion, field=where)
        except GrammarError as err:
            raise PolicyInputError(str(err)) from None

    def row(self, image, instruction: str, motion: str | None = None, *, wrist_image=None, state=None,
            fields: Fields = Fields()) -> Row:
        """One request checked and prepared, once: motion, required inputs, image(s), state, prompt."""
        motion = self.check_motion(motion, field=fields.motion)
        self.check_observation(wrist_image, state, wrist_field=fields.wrist_image, state_field=fields.state)
        pixels = self.prepare_image(image, field=fields.image)
        wrist = self.prepare_image(wrist_image, field=fields.wrist_image) if self.wrist_camera else None
        proprio = self.prepare_state(state, field=fields.state) if self.state_dim else None
        prompt = self.checked_prompt(instruction, motion, field=fields.instruction)
        start = "action" if motion is not None or not self.generates_motion or self.skip_motion else "motion"
        return Row(pixels, wrist, proprio, prompt, motion, start)

    def padded_length(self, length: int) -> int:
        """The static prompt width a prompt of ``length`` tokens is padded to."""
        return min(-(-length // self.prompt_bucket) * self.prompt_bucket, self.prompt_len)

    def stack(self, rows: Sequence[Row]) -> ModelInputs:
        """Rows -> one batch, prompts right-padded to a multiple of ``prompt_bucket`` (a handful of static shapes)."""
        width = self.padded_length(max(len(row.prompt) for row in rows))
        tokens = np.full((len(rows), width), QWEN.pad, np.int32)
        lengths = np.zeros(len(rows), np.int32)
        for b, row in enumerate(rows):
            tokens[b, : len(row.prompt)] = row.prompt
            lengths[b] = len(row.prompt)
        starts = np.asarray([self.grammar.action_start if row.start == "action" else self.grammar.motion_start
                             for row in rows], np.int32)
        wrist = np.stack([row.wrist for row in rows]) if self.wrist_camera else None
        proprio = np.stack([row.proprio for row in rows]) if self.state_dim else None
        return ModelInputs(np.stack([row.pixels for row in rows]), wrist, proprio, tokens, lengths, starts, width)
